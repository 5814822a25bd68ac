#!/bin/sh
# Regenerate every file in sample_data/ with `imutool simulate` (deterministic per seed: the files come
# out the same each time, except the `created:` line of the calibration YAMLs).
# Usage: sample_data/make.sh            (uses `imutool` from PATH, or IMUTOOL=/path/to/imutool)
set -eu
cd "$(dirname "$0")"
IMUTOOL=${IMUTOOL:-imutool}

# six-pose accelerometer session: the six faces in random order, 3-5 s still each, default MEMS errors
$IMUTOOL simulate six-pose --seed 1 -o six-pose.mcap --truth-calibration six-pose-truth.yaml

# multi-pose session: 18 poses (faces + 12 edges), 1 deg axis misalignment, faces placed 2 deg off
$IMUTOOL simulate six-pose --poses 18 --acc-misalignment-deg 1 --pose-error-deg 2 --seed 2 \
    -o multi-pose.mcap --truth-calibration multi-pose-truth.yaml

# magnetometer dance covering the sphere, magnetometer at 50 Hz beside the 100 Hz IMU
$IMUTOOL simulate mag-dance --seed 3 --mag-rate 50 -o mag-dance.mcap --truth-calibration mag-dance-truth.yaml

# lying still for the gyroscope bias (CSV)
$IMUTOOL simulate static --seed 5 --duration 30 -o static.csv --truth-calibration static-truth.yaml

# motion run with ground truth: figure eight, 30 s, as MCAP and as CSV (same samples); its true
# calibration is figure8-calibration.yaml (what `imutool fuse -c` takes)
$IMUTOOL simulate figure8 --seed 4 --duration 30 -o figure8.mcap --truth figure8-truth.csv --truth-calibration figure8-calibration.yaml
$IMUTOOL simulate figure8 --seed 4 --duration 30 -o figure8.csv
