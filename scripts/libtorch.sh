#!/usr/bin/env bash
# Provision a CPU-only libtorch 2.13.0 for tch 0.26 without the CUDA stack.
#
# Idempotent: does nothing when third_party/libtorch already holds the right version.
# Recipe (see ../shared/TECH.md): the PyPI wheel torch==2.13.0 carries a full libtorch; of its CUDA
# dependencies only libcudart.so.13 and libcupti.so.13 are NEEDED by libtorch_cpu.so. We extract
# the CPU libraries and leave out libtorch_cuda*.so / libc10_cuda.so, because torch-sys links
# torch_cuda whenever that file exists.
#
# Usage: scripts/libtorch.sh            -> prints the libtorch directory on stdout
# A user's own LIBTORCH (e.g. a CUDA build on a GPU machine) wins: then this script does nothing.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [[ -n "${LIBTORCH:-}" ]]; then
  echo "$LIBTORCH"
  exit 0
fi
dest="$root/third_party/libtorch"
version="2.13.0"
if [[ -f "$dest/.complete" ]] && [[ "$(cat "$dest/.complete")" == "$version" ]]; then
  echo "$dest"
  exit 0
fi

dl="$root/third_party/.wheels"
mkdir -p "$dl"
echo "libtorch: fetching torch==$version and two CUDA runtime wheels with pip (~540 MB, once)" >&2
python3 -m pip download --quiet --no-deps -d "$dl" "torch==$version" \
  'nvidia-cuda-runtime>=13.0,<13.1' 'nvidia-cuda-cupti>=13.0,<13.1' >&2

tmp="$root/third_party/.libtorch.partial"
rm -rf "$tmp"
mkdir -p "$tmp/lib"
torch_whl="$(ls "$dl"/torch-"$version"-*.whl | head -n1)"
python3 - "$torch_whl" "$tmp" "$dl" <<'PY'
import sys, zipfile, os, glob, shutil
whl, out, dl = sys.argv[1], sys.argv[2], sys.argv[3]
keep_libs = {"libtorch_cpu.so", "libc10.so", "libtorch.so", "libgomp.so.1", "libshm.so",
             "libtorch_global_deps.so"}
with zipfile.ZipFile(whl) as z:
    for name in z.namelist():
        if name.startswith("torch/include/") or name.startswith("torch/share/"):
            z.extract(name, out)
        elif name.startswith("torch/lib/") and os.path.basename(name) in keep_libs:
            z.extract(name, out)
        elif name == "torch/version.py":
            z.extract(name, out)
for w in glob.glob(os.path.join(dl, "nvidia_cuda_*.whl")):
    with zipfile.ZipFile(w) as z:
        for name in z.namelist():
            base = os.path.basename(name)
            if base.startswith("libcudart.so.13") or base.startswith("libcupti.so.13"):
                with z.open(name) as src, open(os.path.join(out, "lib", base), "wb") as dst:
                    shutil.copyfileobj(src, dst)
# flatten torch/{lib,include,share} into the libtorch layout
for sub in ("include", "share"):
    shutil.move(os.path.join(out, "torch", sub), os.path.join(out, sub))
for entry in os.listdir(os.path.join(out, "torch", "lib")):
    shutil.move(os.path.join(out, "torch", "lib", entry), os.path.join(out, "lib", entry))
shutil.move(os.path.join(out, "torch", "version.py"), os.path.join(out, "version.py"))
shutil.rmtree(os.path.join(out, "torch"))
PY
echo "$version" > "$tmp/build-version"
echo "$version" > "$tmp/.complete"
rm -rf "$dest"
mv "$tmp" "$dest"
rm -rf "$dl"
echo "$dest"
