#!/bin/bash
# After the running smc tuning (pid $1): per controller, its paired calm-vs-flight sweeps,
# then the next tuning; one heavy process at a time.
cd "$(dirname "$0")/../.."
export PYTHONPATH=$PWD
while kill -0 "$1" 2>/dev/null; do sleep 10; done
echo "=== smc tune ended $(date -u +%FT%TZ)"
for c in smc bsc pftc flc aftc; do
  if [ "$c" != smc ]; then
    echo "=== $c tune start $(date -u +%FT%TZ)"
    nice -n 10 python -m qbjax.cli.main tune configs/tune_${c}_flight.yaml --install -q \
      > results/tuning_flight/$c.log 2>&1
    echo "=== $c tune rc=$? end $(date -u +%FT%TZ)"
  fi
  if [ -f configs/gains_flight/$c.yaml ]; then
    nice -n 10 python studies/gains_by_world.py provenance
    nice -n 10 python studies/gains_by_world.py write
    echo "=== $c sweeps start $(date -u +%FT%TZ)"
    nice -n 10 python studies/gains_by_world.py run --only $c > results/gains_by_world/sweeps_$c.log 2>&1
    echo "=== $c sweeps end $(date -u +%FT%TZ)"
    nice -n 10 python studies/gains_by_world.py table > /dev/null 2>&1
  else
    echo "=== $c: no flight gains installed"
  fi
done
