#!/bin/bash
# After the running bsc tuning (pid $1): its paired sweeps; then, since no further tuning can
# finish before the deadline, the calibrated world's envelope, the calm gains of the other
# controllers in fault15_flight.yaml, and the Chapter 5 and 4 studies in the calibrated world.
cd "$(dirname "$0")/../.."
export PYTHONPATH=$PWD
while kill -0 "$1" 2>/dev/null; do sleep 10; done
echo "=== bsc tune ended $(date -u +%FT%TZ)"
if [ -f configs/gains_flight/bsc.yaml ]; then
  nice -n 10 python studies/gains_by_world.py provenance
  nice -n 10 python studies/gains_by_world.py write
  echo "=== bsc sweeps start $(date -u +%FT%TZ)"
  nice -n 10 python studies/gains_by_world.py run --only bsc > results/gains_by_world/sweeps_bsc.log 2>&1
  echo "=== bsc sweeps end $(date -u +%FT%TZ)"
  nice -n 10 python studies/gains_by_world.py table > /dev/null 2>&1
fi
echo "=== envelope flight start $(date -u +%FT%TZ)"
nice -n 10 python studies/fault_envelope.py --world flight > results/tuning_flight/envelope_flight.log 2>&1
echo "=== envelope flight rc=$? end $(date -u +%FT%TZ)"
nice -n 10 python studies/gains_by_world.py write --single
echo "=== singles start $(date -u +%FT%TZ)"
nice -n 10 python studies/gains_by_world.py run --only flc pftc aftc > results/gains_by_world/sweeps_single.log 2>&1
echo "=== singles end $(date -u +%FT%TZ)"
nice -n 10 python studies/gains_by_world.py table > /dev/null 2>&1
echo "=== chapter5 flight start $(date -u +%FT%TZ)"
nice -n 10 python studies/chapter5.py --world flight --skip-design > results/tuning_flight/chapter5_flight.log 2>&1
echo "=== chapter5 flight rc=$? end $(date -u +%FT%TZ)"
echo "=== chapter4 flight start $(date -u +%FT%TZ)"
nice -n 10 python studies/chapter4.py --world flight > results/tuning_flight/chapter4_flight.log 2>&1
echo "=== chapter4 flight rc=$? end $(date -u +%FT%TZ)"
