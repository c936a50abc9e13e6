#!/usr/bin/env bash
# One collection of the first day on the two fake UR controllers with the simulated camera, as a user makes it:
# `rodservo init`, `check`, (`snapshot --tune --write`: the tuned settings, unless `untuned`), then `collect`.
# The collection is the data `bench/sample_count.py` trains on (the README's "How many samples" table).
#
#     bench/fake_arm_collection.sh DIR SAMPLES [tuned|untuned]
#
# The fakes listen on two free loopback addresses (not the README's 127.0.0.2/3) and end with this script.
# Real time: ~9.8 samples a second (10 000 samples ≈ 17 min). Run it alone: `flock /work/heavy.lock nice -n 5 ...`.
set -euo pipefail
dir=$1; n=$2; mode=${3:-tuned}
py=${PYTHON:-python}
mkdir -p "$dir"; cd "$dir"
# FAKE_HOSTS="A B": the fakes on these two loopback addresses (a resumed collection keeps its own)
read -r L R < <({ [ -n "${FAKE_HOSTS:-}" ] && echo "$FAKE_HOSTS"; } || $py - <<'PY'
import random, socket
def free(h):
    for p in (30004, 30003, 29999):
        with socket.socket() as s:
            try:
                s.bind((h, p))
            except OSError:
                return False
    return True
out = []
while len(out) < 2:
    h = f"127.{random.randint(64, 127)}.{random.randint(0, 255)}.{random.randint(2, 250)}"
    if h not in out and free(h):
        out.append(h)
print(*out)
PY
)
$py -m rodservo.testing.fake_ur --host "$L" --planar-pose=0.35,0,0 --exit-with-parent >fake_left.log 2>&1 &
$py -m rodservo.testing.fake_ur --host "$R" --planar-pose=0.35,0,0 --exit-with-parent >fake_right.log 2>&1 &
trap 'kill %1 %2 2>/dev/null || true' EXIT
# the fakes stand for controllers on machines of their own: on a shared PC they get the CPU first (as the tests do)
renice -n -10 -p "$(jobs -p %1)" "$(jobs -p %2)" >/dev/null 2>&1 || true
for _ in $(seq 120); do grep -q "fake_ur ready" fake_left.log fake_right.log 2>/dev/null && \
  [ "$(cat fake_left.log fake_right.log | grep -c 'fake_ur ready')" = 2 ] && break; sleep 1; done
arms=(--arm-host "left=$L" --arm-host "right=$R" --camera sim)
[ -f dual_ur5.yaml ] || $py -m rodservo.cli init
resume=0; [ ! -f data/rod1/manifest.json ] || resume=1  # a collection this script began: continue it
[ $resume = 1 ] || $py -m rodservo.cli check --config dual_ur5.yaml "${arms[@]}"
if [ "$mode" = tuned ] && [ $resume = 0 ]; then
  $py -m rodservo.cli snapshot --config dual_ur5.yaml "${arms[@]}" --tune --write --out snapshot.png
fi
t0=$(date +%s)
collect=($py -m rodservo.cli collect --config dual_ur5.yaml --samples "$n" --out data/rod1 "${arms[@]}" --no-progress)
stops=0
[ $resume = 0 ] || { $py -m rodservo.cli home --config dual_ur5.yaml "${arms[@]}"; collect+=(--resume); }
until "${collect[@]}"; do  # a stop on a busy PC (exit 1): as its line says, home, then --resume
  [ $((++stops)) -le 100 ] || exit 1
  for _ in 1 2 3 4; do $py -m rodservo.cli home --config dual_ur5.yaml "${arms[@]}" && break; sleep 2; done
  [ "${collect[-1]}" = --resume ] || collect+=(--resume)
done
echo "stops on the way: $stops"
echo "collected $n samples ($mode) in $(( $(date +%s) - t0 )) s"
