#!/usr/bin/env bash
# One-time, idempotent set-up: a project-local Python environment (.venv, git-ignored)
# with the pinned onnxruntime, pycolmap and ray, and a release build of the Rust workspace.
# Re-running it only redoes what changed.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

python="${PYTHON:-python3}"
req="scripts/requirements.txt"
stamp=".venv/.requirements.sha256"
want="$(sha256sum "$req" | cut -d' ' -f1)"

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $("$python" --version)"
  "$python" -m venv .venv
fi
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "setup: installing $(grep -v '^#' "$req" | tr '\n' ' ')"
  .venv/bin/python -m pip install --quiet --disable-pip-version-check -r "$req"
  echo "$want" > "$stamp"
else
  echo "setup: .venv is up to date"
fi

lib="$(ls .venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* 2>/dev/null | head -n1 || true)"
if [ -z "$lib" ]; then
  echo "setup: onnxruntime's shared library is missing from .venv; delete .venv and run scripts/setup.sh again" >&2
  exit 1
fi
.venv/bin/python -c "import pycolmap, onnxruntime, onnx, PIL, ray; print('setup: pycolmap', pycolmap.__version__, '/ onnxruntime', onnxruntime.__version__, '/ onnx', onnx.__version__, '/ ray', ray.__version__)"

# The project's models directory, target/models: the catalog of ../shared/models-aliked with
# its ALIKED graphs rewritten to read the four scales at the keypoints (the same outputs in
# about half the time; scripts/aliked_sparse_head.py checks their parity as it writes them).
aliked_source="$root/../shared/models-aliked"
models_out="target/models"
if [ -f "$aliked_source/models.toml" ]; then
  want_models="$(cat scripts/aliked_sparse_head.py "$aliked_source/models.toml" | sha256sum | cut -d' ' -f1)"
  if [ "$(cat "$models_out/.stamp" 2>/dev/null)" != "$want_models" ] || [ ! -f "$models_out/models.toml" ]; then
    echo "setup: writing $models_out from $aliked_source"
    .venv/bin/python scripts/aliked_sparse_head.py --models "$aliked_source" --out "$models_out"
    echo "$want_models" > "$models_out/.stamp"
  else
    echo "setup: $models_out is up to date"
  fi
else
  echo "setup: no $aliked_source/models.toml: $models_out not written (the tools then need --models DIR)" >&2
fi

echo "setup: building the Rust workspace (release)"
cargo build --release --workspace --quiet
echo "setup: done. Binaries: target/release/mapper, target/release/localizer"
