#!/usr/bin/env bash
# Create a SEPARATE venv holding lerobot's DiffusionPolicy beside our pins (torch 2.13.0 CPU, diffusers 0.43.0),
# for the lerobot row of bench.perf.peers (bench/perf/peers_lerobot.py). The project's own venv is never touched.
#
#   bash scripts/lerobot_venv.sh [VENV]        (default: ~/.cache/dexbench/lerobot-venv; env LEROBOT_VENV too)
#
# Why lerobot 0.3.2: every lerobot release on the index after it caps torch below our pin (0.3.3-0.4.3: torch<2.8,
# 0.4.4: torch<2.11, diffusers<0.36); 0.3.2 declares torch>=2.2.1, diffusers>=0.27.2, torchvision>=0.21 with no
# upper bound, so it resolves with torch==2.13.0 and diffusers==0.43.0. torch is installed FIRST, from the CPU
# wheel, and constrained, so no CUDA build is pulled. Only the registry is used; nothing is downloaded at run time.
# pip then takes torchvision 0.28.0, on the registry only as its CUDA 13 build: see the check at the end.
# Cost here: about 2.1 GB on disk (pyarrow, opencv, rerun-sdk, wandb, cmake, ... that lerobot requires) and about
# 2 minutes on 2 cores from the local registry mirror. Idempotent: a second run only re-checks.
set -euo pipefail
VENV="${1:-${LEROBOT_VENV:-$HOME/.cache/dexbench/lerobot-venv}}"
PY="${PYTHON:-python3}"
LEROBOT_VERSION="${LEROBOT_VERSION:-0.3.2}"
TORCH_SPEC="${TORCH_SPEC:-torch==2.13.0+cpu}"
DIFFUSERS_SPEC="${DIFFUSERS_SPEC:-diffusers==0.43.0}"

echo "[lerobot_venv] venv: $VENV"
"$PY" -m venv "$VENV"
PIP=("$VENV/bin/python" -m pip --disable-pip-version-check)
CONS="$VENV/dexbench-constraints.txt"
printf '%s\n' "$TORCH_SPEC" "$DIFFUSERS_SPEC" > "$CONS"
"${PIP[@]}" install -q --upgrade pip
"${PIP[@]}" install "$TORCH_SPEC"
"${PIP[@]}" install -c "$CONS" "lerobot==$LEROBOT_VERSION" "$DIFFUSERS_SPEC"
# Check: DiffusionPolicy imports. The registry's only torchvision for torch 2.13 is 0.28.0+cu130 (a CUDA build):
# its C ops cannot load on the CPU torch wheel and its unguarded fake registration of torchvision::nms then makes
# `import torchvision` fail; bench/perf/peers_lerobot.py (stdlib-only at module level) carries the shim its timing child uses.
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$VENV/bin/python" - "$REPO/bench" <<'PY'
import importlib, sys
bench_dir = sys.argv[1]
try:
    import torchvision  # noqa: F401
    shim = False
except RuntimeError as e:
    print("[lerobot_venv] torchvision import failed (" + str(e) + "); using bench/perf/peers_lerobot.py's shim")
    for k in [k for k in sys.modules if k == "torchvision" or k.startswith("torchvision.")]:
        del sys.modules[k]
    sys.path.insert(0, bench_dir)
    importlib.import_module("peers_lerobot")._torchvision_import_shim()
    sys.path.pop(0)
    shim = True
    import torchvision  # noqa: F401
import torch, diffusers
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy  # noqa: F401
from importlib.metadata import version
print("[lerobot_venv] ok: torch", torch.__version__, "torchvision", torchvision.__version__, "diffusers",
      diffusers.__version__, "lerobot", version("lerobot"), "(torchvision shim)" if shim else "")
PY
