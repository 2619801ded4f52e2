# The 17 real RegHead release identities (tests/data/reghead-samples), read from the
# official WebDataset layout. Paths are relative to the working directory: run rhpipe
# from the repository root.
#
#   cargo run --bin rhpipe -- run manifest=manifests/reghead-samples.yaml stage=ingest
#
# The same images in the folder layout:
#   ... ingest.root=tests/data/reghead-samples/images ingest.layout=folder

shards: 2

vocabulary:
  # The release's 10-expression vocabulary; its neutral reference is open_m_open_e.
  neutral: open_m_open_e
  expressions:
    - open_m_open_e
    - halfo_m_o_e
    - close_m_o_e
    - close_m_halfo_e
    - close_m_0_25o_e
    - close_m_0_75o_e
    - close_m_close_e
    - close_m_smile
    - raise_eyebrows
    - frown

ingest:
  root: tests/data/reghead-samples/webdataset
  layout: webdataset
  verify_checksums: true
  decode: true
