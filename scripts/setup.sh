#!/usr/bin/env bash
# Idempotent set-up for rdattack: Debian packages, the Python venv that carries libtorch,
# and the Atari ROMs. Each step says what it does and skips itself when already done.
#   TORCH=cpu (default): libtorch without the CUDA stack (about 1.2 GB)
#   TORCH=cuda:          the full PyPI torch wheel with its CUDA 13 dependencies (about 4.7 GB)
set -euo pipefail
cd "$(dirname "$0")/.."

TORCH_VERSION=2.13.0
ALE_PY_VERSION=0.12.1
VENV=${VENV:-.venv}
TORCH=${TORCH:-cpu}
SLURM=${SLURM:-0}
ROM_DIR=${ROM_DIR:-data/roms}
PYTHON=${PYTHON:-python3}

say() { printf '[setup] %s\n' "$*"; }

# 1. Debian packages: cmake and libclang for atari-env-sys (ALE is built from source);
#    fonts-dejavu-core for the text of the experiment figures; tmux for the test of `rdattack watch`.
#    SLURM=1 adds Slurm's daemons and client commands and munge, for `experiments run --on
#    slurm` against the one-node cluster of scripts/slurm-local.sh (the test suite needs them).
pkgs=(cmake libclang-dev zlib1g-dev g++ unzip fonts-dejavu-core tmux)
[ "$SLURM" = 1 ] && pkgs+=(slurm-wlm munge)
need_pkgs=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || need_pkgs+=("$p")
done
if [ ${#need_pkgs[@]} -gt 0 ]; then
  say "installing Debian packages: ${need_pkgs[*]}"
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_pkgs[@]}"
else
  say "Debian packages present (${pkgs[*]})"
fi

# 2. The venv carrying libtorch for tch.
if [ ! -x "$VENV/bin/python" ]; then
  say "creating Python venv $VENV"
  "$PYTHON" -m venv "$VENV"
fi
have_torch=$("$VENV/bin/python" -c 'import importlib.metadata as m; print(m.version("torch"))' 2>/dev/null || true)
if [ "$have_torch" != "$TORCH_VERSION" ]; then
  if [ "$TORCH" = cuda ]; then
    say "installing torch==$TORCH_VERSION with CUDA into $VENV (about 4.7 GB)"
    "$VENV/bin/pip" install -q "torch==$TORCH_VERSION"
  else
    say "installing CPU-lean torch==$TORCH_VERSION into $VENV (about 1.2 GB; TORCH=cuda for the full wheel)"
    "$VENV/bin/pip" install -q --no-deps "torch==$TORCH_VERSION" \
      nvidia-cuda-runtime==13.0.96 nvidia-cuda-cupti==13.0.85
  fi
else
  say "torch $TORCH_VERSION present in $VENV"
fi

# 3. ROMs for Pong and Breakout, from the ale-py wheel.
declare -A MD5=( [pong]=60e0ea3cbe0913d39803477945e9e5ec [breakout]=f34f08e5eb96e500e851a80be3277a56 )
mkdir -p "$ROM_DIR"
missing=0
for g in pong breakout; do
  if [ -f "$ROM_DIR/$g.bin" ] && [ "$(md5sum "$ROM_DIR/$g.bin" | cut -d' ' -f1)" = "${MD5[$g]}" ]; then :; else missing=1; fi
done
if [ $missing = 1 ]; then
  say "fetching ROMs from the ale-py==$ALE_PY_VERSION wheel into $ROM_DIR"
  tmp=$(mktemp -d)
  "$VENV/bin/pip" download -q --no-deps -d "$tmp" "ale-py==$ALE_PY_VERSION"
  for g in pong breakout; do
    unzip -q -o -j "$tmp"/ale_py-*.whl "ale_py/roms/$g.bin" -d "$ROM_DIR"
    got=$(md5sum "$ROM_DIR/$g.bin" | cut -d' ' -f1)
    [ "$got" = "${MD5[$g]}" ] || { echo "[setup] $g.bin has md5 $got, expected ${MD5[$g]}" >&2; exit 1; }
  done
  rm -rf "$tmp"
else
  say "ROMs present and verified in $ROM_DIR"
fi
# 4. numpy and safetensors for examples/load_qnet.py (a checkpoint opened without libtorch).
NUMPY_VERSION=2.4.6
SAFETENSORS_VERSION=0.8.0
have_np=$("$VENV/bin/python" -c 'import importlib.metadata as m; print(m.version("numpy"), m.version("safetensors"))' 2>/dev/null || true)
if [ "$have_np" != "$NUMPY_VERSION $SAFETENSORS_VERSION" ]; then
  say "installing numpy==$NUMPY_VERSION and safetensors==$SAFETENSORS_VERSION into $VENV (examples/load_qnet.py)"
  "$VENV/bin/pip" install -q "numpy==$NUMPY_VERSION" "safetensors==$SAFETENSORS_VERSION"
else
  say "numpy $NUMPY_VERSION and safetensors $SAFETENSORS_VERSION present in $VENV"
fi
say "done"
