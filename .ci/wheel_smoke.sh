#!/usr/bin/env bash
# The wheel outside the checkout: build it, install it (with the `extra` install) in a fresh venv, and run the
# entry points from a folder that is not the checkout, so that nothing is read from the source tree.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PYTHON=${PYTHON:-python3}
TORCH_INSTALL=${TORCH_INSTALL:-torch==2.13.0}
WORK=$(mktemp -d /tmp/sb3_adt-wheel-XXXXXX)
trap 'rm -rf "$WORK"' EXIT

"$ROOT/.venv/bin/python" -m pip wheel --quiet --no-deps . -w "$WORK/dist"
WHEEL=$(ls "$WORK"/dist/sb3_adt-*.whl)
for member in sb3_adt/py.typed sb3_adt/zoo/configs/cpu/vadt.yml sb3_adt/zoo/configs/gadt.yml LICENSE; do
  "$ROOT/.venv/bin/python" -c "import sys, zipfile; names = zipfile.ZipFile(sys.argv[1]).namelist(); \
assert any(n == sys.argv[2] or n.endswith('/' + sys.argv[2]) for n in names), sys.argv[2] + ' not in the wheel'" \
    "$WHEEL" "$member"
done

"$PYTHON" -m venv "$WORK/venv"
PY="$WORK/venv/bin/python"
$PY -m pip install --quiet --upgrade pip
$PY -m pip install --quiet $TORCH_INSTALL
$PY -m pip install --quiet "$WHEEL[extra]"

cd "$WORK"
export MINARI_DATASETS_PATH="$WORK/minari"
$PY -c "import sb3_adt, sys; sys.exit(0 if not sb3_adt.__file__.startswith('$ROOT') else 'imported from the checkout')"
$PY -m sb3_adt --critic-steps 50 --steps 20 --episodes 2 --out runs
$PY -m sb3_adt.datasets list
# A config shipped in the wheel, found by its name under the package's configs.
$PY -m sb3_adt.zoo train --algo vadt --env Pendulum-v1 -conf cpu/vadt.yml -f logs -n 12 --eval-freq 6 \
  --eval-episodes 1 --num-threads 1 --seed 0 -params critic_steps:10 batch_size:8 context_len:4 warmup_steps:2 \
  "policy_kwargs:dict(d_model=16, n_layers=1)"
test -f logs/vadt/Pendulum-v1_1/Pendulum-v1.zip
$PY -m sb3_adt info runs/*/vadt.zip
echo "wheel smoke: OK ($(basename "$WHEEL"))"
