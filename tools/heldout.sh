#!/usr/bin/env bash
# The held-out and development figures of a checkpoint, as the model card reports them, on the
# sets tools/campaign_data.sh makes (clean = the mediapipe-studio detector model, body
# estimated unless it says recording, IMU noise; two evals at a time, 1 thread each).
#
#   tools/heldout.sh WORK CKPT OUT [dev|heldout|recording|all [EVAL OPTIONS...]]   (default: all)
#   e.g. PYTHON=.venv/bin/python tools/heldout.sh /work/campaign src/diffcap/assets/model /tmp/ev
#   options after the fourth argument go to every eval, e.g. --translation-checkpoint DIR
#
# dev: WORK/dev/{youthful,accad[,cmu-daz-14,reversed-youthful,reversed-accad]} (choosing checkpoints and settings); heldout: every held-out
# set refined, --no-refine and without the camera, and the youthful faults; recording: the
# youthful faults on the true bones (--body recording). One JSON per run in OUT, then a summary.
set -euo pipefail
WORK=${1:?work folder of tools/campaign_data.sh}; CKPT=${2:?checkpoint}; OUT=${3:?output folder}
WHAT=${4:-all}
EXTRA=("${@:5}")
case "$WHAT" in dev|heldout|recording|all) ;;
  *) echo "heldout.sh: the fourth argument is dev, heldout, recording or all, not '$WHAT'" >&2; exit 2;; esac
PY=${PYTHON:-python}
mkdir -p "$OUT"; rm -f "$OUT/failed.txt"
ev() {  # name set condition [eval options]; a failed eval is named in OUT/failed.txt
  local name=$1 set=$2 cond=$3; shift 3
  $PY -m diffcap eval --checkpoint "$CKPT" --data "$WORK/$set" --format bvh --condition "$cond" \
    --imu-noise --threads 1 --json "$OUT/$name.json" "$@" ${EXTRA[@]+"${EXTRA[@]}"} > /dev/null 2>> "$OUT/err.log" \
    || echo "$name" >> "$OUT/failed.txt"
}
sets() {  # the held-out sets, refined / diffusion only / no camera
  for s in "$@"; do
    ev "$s" "heldout/$s" clean
    ev "$s.norefine" "heldout/$s" clean --no-refine
    ev "$s.nocam" "heldout/$s" clean --method diffcap-no-camera
  done
}
if [ "$WHAT" = dev ] || [ "$WHAT" = all ]; then
  ev dev.youthful dev/youthful clean & ev dev.accad dev/accad clean & wait
  if [ -d "$WORK/dev/cmu-daz-14" ]; then ev dev.cmu-daz-14 dev/cmu-daz-14 clean; fi
  for s in youthful accad; do  # played backwards (tools/campaign_data.sh, session 20)
    if [ -d "$WORK/dev/reversed-$s" ]; then ev "dev.reversed-$s" "dev/reversed-$s" clean; fi
  done
fi
if [ "$WHAT" = heldout ] || [ "$WHAT" = all ]; then
  (sets youthful bn1-6 accad-female1
   for c in oracle occluded out-of-view; do ev "youthful.$c" heldout/youthful "$c"; done) &
  (sets bn1-77 cmu-daz-14
   for c in wrong-person swap-legs; do ev "youthful.$c" heldout/youthful "$c"; done) &
  wait
fi
if [ "$WHAT" = recording ] || [ "$WHAT" = all ]; then
  (for c in oracle clean occluded; do ev "youthful.rec.$c" heldout/youthful "$c" --body recording; done) &
  (for c in out-of-view wrong-person swap-legs; do ev "youthful.rec.$c" heldout/youthful "$c" --body recording; done) &
  wait
fi
$PY - "$OUT" <<'PY'
import json, pathlib, sys
for f in sorted(pathlib.Path(sys.argv[1]).glob("*.json")):
    d = json.loads(f.read_text())
    print(f"{f.stem:28s} MPJPE {d['mpjpe_mm']:6.2f}  PA {d['pa_mpjpe_mm']:6.2f}  JDM {d['jdm_mpjpe_mm']:6.1f}  "
          f"jitter {d['jitter']:.2f} (truth {d['gt_jitter']:.2f})  root {d['root_err_m']:.3f} m  "
          f"{d['sequences']} clips, {'/'.join(d['keypoints'])}, body {'/'.join(d['body'])}"
          + (f"  own skeleton {d['own_mpjpe_mm']:6.2f}" if "own_mpjpe_mm" in d else ""))
PY
if [ -e "$OUT/failed.txt" ]; then
  echo "heldout.sh: failed (see $OUT/err.log): $(tr '\n' ' ' < "$OUT/failed.txt")" >&2; exit 1
fi
