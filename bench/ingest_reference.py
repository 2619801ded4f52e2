"""The Python loop people write instead of rhpipe's ingest: stream a WebDataset tar with
`tarfile`, SHA-256 every image, and (with --decode) decode it with Pillow. Prints the
seconds it took on its last line. Single process, as such scripts usually are.

Usage: ingest_reference.py SHARD.tar [--decode|--no-decode]
"""
import hashlib
import io
import sys
import tarfile
import time

from PIL import Image

path, decode = sys.argv[1], (len(sys.argv) < 3 or sys.argv[2] == "--decode")
started = time.perf_counter()
images = 0
with tarfile.open(path) as tar:
    for member in tar:
        if not member.isfile() or not member.name.endswith((".jpg", ".png")):
            continue
        data = tar.extractfile(member).read()
        hashlib.sha256(data).hexdigest()
        if decode:
            with Image.open(io.BytesIO(data)) as img:
                img.load()
                img.size, img.mode
        images += 1
elapsed = time.perf_counter() - started
print(f"{images} images")
print(f"{elapsed:.6f}")
