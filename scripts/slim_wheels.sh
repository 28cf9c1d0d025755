#!/usr/bin/env bash
# The device tool carries at most 64 MiB: .whl (44 MB) leaves too little room for a goal-view
# store and a checkpoint. This writes .whl-slim/ (about 17 MB), the same wheels without what a
# headless training run never loads: mujoco's viewer and studio (experimental/), its Filament
# renderer, C headers and plugins, mjx's test assets, and the OpenGL/GLFW wheels (mujoco imports
# its GL renderer only when they are there). Install it as scripts/gpu_env.sh installs .whl:
# WHEELS=.whl-slim. Ignore the folder: echo /.whl-slim/ >> .git/info/exclude
set -euo pipefail
cd "$(dirname "$0")/.."
rm -rf .whl-slim && mkdir .whl-slim
for w in .whl/*.whl; do
  case $(basename "$w") in pyopengl-*|glfw-*) continue ;; esac
  cp "$w" .whl-slim/
done
zip -q -d .whl-slim/mujoco-[0-9]*.whl 'mujoco/experimental/*' 'mujoco/_render_filament*' 'mujoco/include/*' 'mujoco/plugin/*'
zip -q -d .whl-slim/mujoco_mjx-*.whl 'mujoco/mjx/test_data/*'
du -sh .whl-slim
