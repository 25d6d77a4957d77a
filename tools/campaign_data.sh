#!/usr/bin/env bash
# Everything a training campaign reads, rebuilt from ../shared/data on a fresh machine: the
# unpacked archives, the shards (current data path), and the held-out and development sets as
# folders of links. Each part is skipped when it is already there, so running it again is cheap.
#
#   tools/campaign_data.sh SHARED_DATA WORK
#   e.g. PYTHON=.venv/bin/python tools/campaign_data.sh ../shared/data /work/campaign
#
# Shards: the mediapipe-studio detector model under the capture conditions, --twist-reference
# rest, 2 variants per clip, and each clip's mirror image (--mirror; the 3,029 images took
# 189 s on 2 cores and 2.4 GB, beside the originals' 2.4 GB); hold-outs are not
# removed from the shards, the train command excludes them (--exclude '_youthful_|^Female1|^14_').
# Held out (reported; docs/MODEL_CARD.md): WORK/heldout/{youthful, bn1-6, bn1-77, accad-female1,
# cmu-daz-14}. Development (choosing settings and checkpoints, never reported as held out):
# WORK/dev/{youthful, accad, cmu-daz-14, youthful-b, accad-b, reversed-youthful, reversed-accad}, disjoint from the held-out clips (subject 14's
# clips are excluded from training; its other half is held out). tools/heldout.sh WORK CKPT OUT
# evaluates a checkpoint on them as the model card reports it.
set -euo pipefail
SHARED=${1:?shared data folder}; WORK=${2:?work folder}
PY=${PYTHON:-python}
mkdir -p "$WORK/data" "$WORK/shards"
unpack() {  # archive dest
  [ -e "$2/.unpacked" ] || { echo "== unpack $1 $(date +%T)"; mkdir -p "$2" && tar -xJf "$1" -C "$2" && touch "$2/.unpacked"; }
}
unpack "$SHARED/bandai-namco-2/bandai-namco-2-train.tar.xz" "$WORK/data/bn2"
unpack "$SHARED/cmu-iclone/cmu-iclone-subjects-001-007.tar.xz" "$WORK/data/cmu"
unpack "$SHARED/accad/accad-bvh.tar.xz" "$WORK/data/accad"
unpack "$SHARED/cmu-daz-08-14/cmu-daz-08-14.tar.xz" "$WORK/data/cmudaz"
unpack "$SHARED/bandai-namco-1-part/bandai-namco-1-part.tar.xz" "$WORK/data/bn1"
for src in bn2 cmu accad cmudaz; do
  # --mirror (session 13): each clip's left/right mirror image too, as <stem>_mirror.npz; a
  # folder made before it gets only the images added (existing shards are skipped)
  [ -e "$WORK/shards/$src/.mirrored" ] && continue
  echo "== shards $src $(date +%T)"
  $PY -m diffcap preprocess --data "$WORK/data/$src" --format bvh --out "$WORK/shards/$src" \
    --variants 2 --workers 2 --twist-reference rest --mirror
  touch "$WORK/shards/$src/.mirrored"
done
mkdir -p "$WORK/shards/all"
for src in bn2 cmu accad cmudaz; do  # one folder of links (the train command reads one folder)
  for f in "$WORK/shards/$src"/*.npz; do ln -sf "$f" "$WORK/shards/all/"; done
done
link_set() {  # name source-folder grep-pattern modulus remainder
  local out="$WORK/$1"
  rm -rf "$out"; mkdir -p "$out"
  find "$WORK/data/$2" -name '*.bvh' | grep -- "$3" | sort | awk -v n="$4" -v r="$5" 'NR % n == r' |
    while read -r f; do ln -sf "$f" "$out/"; done
  echo "== $1: $(find "$out" -name '*.bvh' | wc -l) clips"
}
link_set heldout/youthful bn2 _youthful_ 9 1
link_set heldout/bn1-6 bn1 . 13 1
link_set heldout/bn1-77 bn1 . 1 0
link_set heldout/accad-female1 accad Female1 8 1
link_set heldout/cmu-daz-14 cmudaz '/14/\|/14_' 2 1
link_set dev/youthful bn2 _youthful_ 18 5
link_set dev/accad accad Female1 8 5
link_set dev/cmu-daz-14 cmudaz '/14/\|/14_' 2 0  # session 17: subject 14's other half
# session 22: wider development sets for settings whose effect is smaller than the small sets'
# noise (disjoint from the held-out and development clips above; excluded from training too)
link_set dev/youthful-b bn2 _youthful_ 9 3
link_set dev/accad-b accad Female1 4 3
# session 20: the development youthful and ACCAD clips played backwards (walking backwards, turns
# the other way: what the translation network gets wrong; docs/translation.md)
for s in youthful accad; do
  [ -e "$WORK/dev/reversed-$s/.done" ] && continue
  rm -rf "$WORK/dev/reversed-$s"
  $PY "$(dirname "$0")/reverse_bvh.py" "$WORK/dev/$s" "$WORK/dev/reversed-$s" && touch "$WORK/dev/reversed-$s/.done"
done
