#!/usr/bin/env bash
# The device bundle of ../shared/gpu/README.md with what the test suite needs beyond it: ../shared/gpu/make-bundle
# (warp-lang, mujoco-warp, mujoco, osqp, qpsolvers, pytest, setuptools into .gpu/a and .gpu/b), then the clarabel
# wheel (qpsolvers' solver in the filters' tests, which the bundle lacks) into part b, whose stage.sh installs every
# wheel there. Run here, from anywhere, once per machine (about 2 minutes); then stage .gpu/a and .gpu/b on the device.
set -euo pipefail
cd "$(dirname "$0")/.."
../shared/gpu/make-bundle
pip=.venv/bin/pip
[ -x "$pip" ] || pip="python3 -m pip"
$pip download clarabel --only-binary=:all: --python-version 3.12 --platform manylinux_2_17_x86_64 --no-deps -d .gpu/b
ls .gpu/b/clarabel-*.whl
