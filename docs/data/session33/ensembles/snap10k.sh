#!/bin/bash
# 2-member snapshot ensembles {5k, 10k} of the six 10k runs of results.md 1y
export OMP_NUM_THREADS=1
for pair in "runs/repro10k/train/q2f/seed4/q2f 4" "runs/s29/base_s1/q2f 1" "runs/s29/b128tf2_s0/q2f 0" "runs/s29/b128tf2_s1/q2f 1" "runs/s30/b128tf2_s2/q2f 2" "runs/s30/b128tf2_s3/q2f 3"; do
  set -- $pair
  .venv/bin/python benchmarks/checkpoint_test.py $1 --seed $2 --ensemble 5000
done
