#!/bin/bash
# The five calibrated-world tunings, one after the other (smc, bsc, pftc, aftc, flc).
cd "$(dirname "$0")/../.."
export PYTHONPATH=$PWD
for c in ${@:-smc bsc pftc aftc flc}; do
  echo "=== $c start $(date -u +%FT%TZ)"
  nice -n 10 python -m qbjax.cli.main tune configs/tune_${c}_flight.yaml --install -q \
    > results/tuning_flight/$c.log 2>&1
  echo "=== $c rc=$? end $(date -u +%FT%TZ)"
done
