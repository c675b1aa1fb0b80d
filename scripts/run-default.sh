#!/bin/sh
# The main job on the built-in default, until the live server lands:
# a synthetic walk of the generic Plug-in Gait subject (skin markers with
# noise, skid and occlusion), solved frame by frame into bone poses.
set -eu
cd "$(dirname "$0")/.."
model=configs/models/pig_fullbody.json
out=build/demo
mkdir -p "$out"
echo "== synthesising 10 s of walking at 120 Hz from $model"
build/bonecap synth --model "$model" --motion walk --seconds 10 --rate 120 \
    --noise-mm 0.5 --skid-mm 5 --occlude 0.02 --seed 1 -o "$out"
echo "== solving $out/walk.c3d"
build/bonecap solve "$out/walk.c3d" --subject "$model" -o "$out/walk_bones.ndjson"
echo "== first frame of $out/walk_bones.ndjson (ground truth in $out/walk_truth.ndjson):"
head -c 600 "$out/walk_bones.ndjson"
echo " ..."
