#!/bin/sh
# mri-demo.sh - the whole MRI workflow of docs/mri.md on the synthetic arm phantom:
# volumes -> labels -> meshes -> markers -> subject (fitted generic bones) -> twist model ->
# a marker trial -> solved bones. Everything is written under OUT; every step's output goes
# to OUT/log/STEP.out and .err, and its time is printed.
#
#   scripts/mri-demo.sh OUT        (from the repository root, after make)
#
# BONECAP names the binary (default build/bonecap). calibrate mri fits the OpenSim generic
# bones of the data folder: BONECAP_DATA, default ../shared/data.
set -eu

if [ $# -ne 1 ] || [ "$1" = "-h" ] || [ "$1" = "--help" ]; then
    echo "usage: scripts/mri-demo.sh OUT" >&2
    exit 2
fi
repo=$(cd "$(dirname "$0")/.." && pwd)
bonecap=${BONECAP:-$repo/build/bonecap}
case $bonecap in /*) ;; *) bonecap=$PWD/$bonecap ;; esac
[ -x "$bonecap" ] || { echo "mri-demo.sh: $bonecap not built (run make)" >&2; exit 1; }
data=${BONECAP_DATA:-$repo/../shared/data}
case $data in /*) ;; *) data=$PWD/$data ;; esac
export BONECAP_DATA="$data"
mkdir -p "$1/log"
cd "$1"

# step NAME ARGS...: runs bonecap ARGS, output in log/NAME.out and .err, prints the time.
step() {
    name=$1
    shift
    echo "\$ bonecap $*"
    t0=$(date +%s%N)
    if ! "$bonecap" "$@" >"log/$name.out" 2>"log/$name.err"; then
        cat "log/$name.err" >&2
        echo "mri-demo.sh: step $name failed (log in $PWD/log)" >&2
        exit 1
    fi
    t1=$(date +%s%N)
    echo "  ($(((t1 - t0) / 1000000)) ms)"
}

# 1. Phantoms: full volumes at the three calibration twists; at 45 and 135 degrees only the
#    truth is used (the held-out poses), which does not depend on the grid.
for p in 0 90 180; do
    step "synth$p" synth mri --pose "$p" -o "p$p"
done
for p in 45 135; do
    step "synth$p" synth mri --pose "$p" --voxel 4,4,8 -o "p$p"
done
# 2. The volume.
step info mri info p0/volume.nii.gz
# 3. Bones and skin from one seed per bone.
mkdir -p seg
step segment mri segment p0/volume.nii.gz --seeds p0/seeds.json --skin -o seg/labels.nii.gz \
    --png png
# 4. Surfaces of every label.
step mesh mri mesh seg/labels.nii.gz -o meshes --max-triangles 5000
# 5. The capsules, named after the phantom's markers.
step markers mri markers p0/volume.nii.gz --names p0/markers.json -o markers.json
# 6. The subject: segmentation, fitted generic bones, markers on their bones.
mkdir -p subj
step calibrate calibrate mri --volume p0/volume.nii.gz --seeds p0/seeds.json \
    --markers markers.json -o subj/subject.json
# 7. The forearm twist model from the three twists.
step twist calibrate twist --pose 0:p0/volume.nii.gz --pose 90:p90/volume.nii.gz \
    --pose 180:p180/volume.nii.gz --seeds 0:p0/seeds.json --seeds 90:p90/seeds.json \
    --seeds 180:p180/seeds.json --subject subj/subject.json -o subj/subject_twist.json

# 8. A trial: one frame per twist (0, 45, 90, 135, 180), the phantom's true capsule centres,
#    as an OpenSim TRC file. The truth's markers are objects {"name", "p", "bone"} in that
#    order; squeezing out the white space makes them one pattern whatever the indentation.
markers_of() {
    tr -d ' \t\r\n' <"$1" | sed 's/.*"markers":\[//' | grep -o '"name":"[^"]*","p":\[[^]]*\]' |
        sed 's/"name":"\([^"]*\)","p":\[\(.*\)\]/\1 \2/'
}
poses="0 45 90 135 180"
names=$(markers_of p0/truth.json | cut -d' ' -f1)
nm=$(echo "$names" | wc -l)
{
    printf 'PathFileType\t4\t(X/Y/Z)\ttrial.trc\n'
    printf 'DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames\n'
    printf '10\t10\t5\t%d\tmm\t10\t1\t5\n' "$nm"
    printf 'Frame#\tTime'
    for n in $names; do printf '\t%s\t\t' "$n"; done
    printf '\n\t'
    i=1
    for n in $names; do printf '\tX%d\tY%d\tZ%d' "$i" "$i" "$i"; i=$((i + 1)); done
    printf '\n'
    f=1
    for p in $poses; do
        printf '%d\t%s' "$f" "$(echo "$f" | awk '{printf "%.3f", ($1 - 1) / 10}')"
        for n in $names; do
            xyz=$(markers_of "p$p/truth.json" | awk -v n="$n" '$1 == n {print $2}')
            [ -n "$xyz" ] || { echo "mri-demo.sh: p$p/truth.json lacks $n" >&2; exit 1; }
            printf '\t%s' "$(echo "$xyz" | tr ',' '\t')"
        done
        printf '\n'
        f=$((f + 1))
    done
} >trial.trc
echo "wrote trial.trc: $nm capsules at twists $poses"
# 9. Solve it with the twist model.
step solve solve trial.trc --subject subj/subject_twist.json -o bones.ndjson
cat log/solve.err
echo "bones: $PWD/bones.ndjson"
