# Sourced by the Makefile and scripts: points tch at the venv's libtorch and the loader at its libraries.
_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
_venv="${VENV:-$_root/.venv}"
_site="$("$_venv/bin/python" -c 'import site; print(site.getsitepackages()[0])' 2>/dev/null)"
# tch builds against the wheel's libtorch directly: importing torch in Python would need
# the CUDA libraries that the CPU-lean install leaves out. The wheels use the C++11 ABI.
export LIBTORCH="$_site/torch"
export LIBTORCH_CXX11_ABI=1
export PATH="$_venv/bin:$PATH"
export LD_LIBRARY_PATH="$_site/torch/lib:$_site/nvidia/cu13/lib:${LD_LIBRARY_PATH:-}"
export RDATTACK_ROM_DIR="${RDATTACK_ROM_DIR:-$_root/data/roms}"
