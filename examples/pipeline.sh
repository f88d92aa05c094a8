#!/usr/bin/env bash
# The whole pipeline on your own recordings (edit the paths). Each step reads only the previous steps' files.
# Run it once; a step that stopped can be rerun alone (steps 1-2 and 4-6 refuse to overwrite their output without
# --force, step 3 resumes and rebuilds only what changed, and its contact sheet is drawn again).
set -euo pipefail
S=recordings            # folder holding session.toml and the videos / tracker logs it names
OUT=work
mkdir -p "$OUT"

# 1. Intrinsics (and the field-of-view circle) from the checkerboard video.
endo calib intrinsics "$S/calibration/calib.mp4" --frame-times "$S/calibration/calib.frames.csv" \
    --board 9x6 --square 2.5 --model auto --out "$OUT/camera.json"

# 2. Hand-eye (marker -> camera), board pose and the tracker-video clock offset from the same recording.
endo calib handeye "$S/calibration/calib.mp4" --frame-times "$S/calibration/calib.frames.csv" \
    --tracker "$S/calibration/track.csv" --tool Endoscope --camera "$OUT/camera.json" \
    --board 9x6 --square 2.5 --out "$OUT/handeye.json"

# 3. The anchored, undistorted 160x160 dataset (rerunning resumes; --workers parallelises sequences).
endo build-dataset "$S/session.toml" --camera "$OUT/camera.json" --handeye "$OUT/handeye.json" \
    --out "$OUT/dataset" --workers 2
endo dataset validate "$OUT/dataset"
endo dataset info "$OUT/dataset" --contact-sheet "$OUT/dataset_frames.png" --force

# 4. Train (the paper's recipe wants a GPU; --preset tiny runs on a 2-core CPU in minutes, --preset mid in 13-17 minutes).
endo train "$OUT/dataset" --out "$OUT/run" --preset paper --device cuda

# 5. Evaluate against the sanity rows and the SfM baseline (pip install -e ".[baselines]" in endo's checkout).
endo eval "$OUT/dataset" --policy "$OUT/run/best.pt" --baseline sfm-sift --split test --out "$OUT/report"

# 6. Everything in the formats of other tools: TUM / KITTI trajectories for evo (export.json names the evo command
#    that reproduces each of endo's figures), one sequence as a COLMAP model for NeRF / splatting, ROS camera_info.
endo export trajectories "$OUT/dataset" --policy "$OUT/run/best.pt" --rollout --format tum --format kitti \
    --out "$OUT/exported"
SEQ=C05_L_pre           # any sequence id of session.toml
endo export colmap "$OUT/dataset" "$SEQ" --out "$OUT/colmap_$SEQ"
endo export camera "$OUT/camera.json" --to ros --out "$OUT/camera_info.yaml"
