#!/usr/bin/env bash
# The real part-labelled EndoVis 2017 frames found on public GitHub (docs/synthetic-data.md, "Real frames for
# sim-to-real"), fetched at pinned commits, laid out as the challenge's release and imported with
# `tipseg import endovis`. The frames are the challenge's data (its terms of use): keep OUT outside the repository.
#
#   bash benchmarks/real_frames.sh /data/real            # clones from github.com (needs the network)
#   GIT_BASE=/mirrors bash benchmarks/real_frames.sh OUT  # from local clones named OWNER+NAME (bare or not)
#
# Writes OUT/endovis17-dev (EndoVis 2017 video 4 frames 0-4 and the Intel sample: 6 frames, the development set
# of sim-to-real decisions) and OUT/endovis17-s3net (frame 0 of videos 1-3 and 5-10: 9 frames, the test set).
set -euo pipefail
OUT=${1:?usage: real_frames.sh OUT}
GIT_BASE=${GIT_BASE:-https://github.com}
TIPSEG=${TIPSEG:-tipseg}
RAW=$OUT/raw
mkdir -p "$RAW"

repo() {  # repo OWNER/NAME COMMIT -> the git dir of a clone holding COMMIT
  local name=$1 commit=$2 dir
  if [ "$GIT_BASE" = https://github.com ]; then
    dir=$RAW/clones/${name/\//+}
    [ -d "$dir" ] || git clone -q --bare "$GIT_BASE/$name" "$dir"
  else
    dir=$GIT_BASE/${name/\//+}
    [ -d "$dir/repo" ] && dir=$dir/repo
  fi
  git --git-dir="$dir" cat-file -e "$commit^{commit}"
  echo "$dir"
}
show() { git --git-dir="$1" show "$2:$3" > "$4"; }  # show GITDIR COMMIT PATH DEST

# 1. duggalrahul/MICCAI17_EndoVis_RoboSeg: video 4 frames 0-4 (its Data/Test holds training frames), one combined mask
G=$(repo duggalrahul/MICCAI17_EndoVis_RoboSeg 915133d7e33f3f0762108e2f4f7e7e95e4a9d345)
C=915133d7e33f3f0762108e2f4f7e7e95e4a9d345
D=$RAW/dev/video4
mkdir -p "$D/left_frames" "$D/ground_truth/All_instruments_labels"
for i in 0 1 2 3 4; do
  show "$G" $C Data/Test/Images/frame00$i.png "$D/left_frames/frame00$i.png"
  show "$G" $C Data/Test/Ground_Truth/frame00$i.png "$D/ground_truth/All_instruments_labels/frame00$i.png"
done

# 2. jlee17/iot-devcloud: the Intel "surgery segmentation" sample, one frame with two instrument masks
G=$(repo jlee17/iot-devcloud 7c8754856b301da6eb4e99aa593efc1a6e43c968)
C=7c8754856b301da6eb4e99aa593efc1a6e43c968
P=python/developer_samples/surgery-segmentation-python/data
D=$RAW/dev/intel_demo
mkdir -p "$D/left_frames" "$D/ground_truth/Left_instrument_labels" "$D/ground_truth/Right_instrument_labels"
show "$G" $C $P/frame.png "$D/left_frames/frame000.png"
show "$G" $C $P/left_frame.png "$D/ground_truth/Left_instrument_labels/frame000.png"
show "$G" $C $P/right_frame.png "$D/ground_truth/Right_instrument_labels/frame000.png"

# 3. myselfbritty/S3Net: frame 0 of training videos 1-3, 5-8 (per-instrument masks) and test videos 9, 10
#    (PartsSegmentation); video 4's frame 0 is the duggalrahul frame 0 (the same file), so it is left out
G=$(repo myselfbritty/S3Net 54d2cdb92beeada8f141efc01f7bb662c8aab8f0)
C=54d2cdb92beeada8f141efc01f7bb662c8aab8f0
S=data/EndoVis_2017/raw_data
for split_n in train:1 train:2 train:3 train:5 train:6 train:7 train:8 test:9 test:10; do
  split=${split_n%%:*} n=${split_n##*:}
  D=$RAW/s3net/instrument_dataset_$n
  mkdir -p "$D/left_frames"
  show "$G" $C $S/$split/instrument_dataset_$n/left_frames/frame000.png "$D/left_frames/frame000.png"
  git --git-dir="$G" ls-tree --name-only $C $S/$split/instrument_dataset_$n/ground_truth/ | while read -r g; do
    mkdir -p "$D/ground_truth/$(basename "$g")"
    show "$G" $C "$g/frame000.png" "$D/ground_truth/$(basename "$g")/frame000.png"
  done
done

"$TIPSEG" import endovis "$RAW/dev" --out "$OUT/endovis17-dev" --overwrite
"$TIPSEG" import endovis "$RAW/s3net" --out "$OUT/endovis17-s3net" --overwrite
"$TIPSEG" validate "$OUT/endovis17-dev"
"$TIPSEG" validate "$OUT/endovis17-s3net"
