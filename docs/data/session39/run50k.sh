#!/bin/bash
# Session 39: QT-Opt seed 1 at 50k with Adam 3e-4 (probe.sh's run at 50k), then its checkpoints
# and their snapshot ensemble on seed 1's 100 test episodes. From the repo root.
TIMESTEPS=50000 bash docs/data/session39/probe.sh qt50k_lr3e-4 1 learning_rate=0.0003
OMP_NUM_THREADS=1 .venv/bin/python benchmarks/checkpoint_test.py runs/s39/qt50k_lr3e-4_s1/qtopt \
  --seed 1 --ensemble 10000
