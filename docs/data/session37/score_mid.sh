#!/bin/bash
# mid-run snapshot ensembles (10k to the newest checkpoint) of the two seed-0 runs
for run in qtopt q2f; do
  OMP_NUM_THREADS=1 .venv/bin/python benchmarks/checkpoint_test.py runs/repro/train/$run/seed0/$run \
    --seed 0 --ensemble 10000 >> runs/s37/score_mid_$run.log 2>&1
done
