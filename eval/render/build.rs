// Links the system Embree 3 (Debian: `apt-get install libembree-dev`, 3.13.5 on Debian 12).
fn main() {
    let header = std::path::Path::new("/usr/include/embree3/rtcore.h");
    let prefix = std::env::var("EMBREE_DIR").ok();
    match &prefix {
        Some(dir) => {
            println!("cargo:rustc-link-search=native={dir}/lib");
        }
        None if !header.exists() => {
            println!("cargo:warning=Embree 3 headers not found at /usr/include/embree3: install it with `apt-get install libembree-dev` (scripts/setup.sh does), or set EMBREE_DIR to its prefix");
        }
        None => {}
    }
    println!("cargo:rustc-link-lib=dylib=embree3");
    println!("cargo:rerun-if-env-changed=EMBREE_DIR");
}
