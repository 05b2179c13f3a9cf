#!/bin/bash
# Session 39: QT-Opt seed 1 at 50k with Adam 3e-4 (reproduce.py's 50k argv otherwise, no kept replay),
# then its checkpoints and their snapshot ensemble on seed 1's 100 test episodes. From the repo root.
out=runs/s39/qt50k_lr3e-4_s1
mkdir -p $out
OMP_NUM_THREADS=1 python benchmarks/learn_bingrasp.py --env BinGrasp-v1 --variants qtopt \
  --seed 1 --timesteps 50000 --image-size 64 --obs-mode rgb_wrist_proprio --eval-freq 2500 \
  --eval-episodes 20 --test-episodes 100 --threads 1 --no-progress --out $out --checkpoint-freq 5000 \
  --resume --pretrain q2opt-recipe/bingrasp_rgb_wrist_proprio_64px_scripted2000_eps20_s0_c14d3dbb-v0 \
  --pretrain-steps 1000 --data-path runs/repro10k/datasets \
  --set kappa=1.0 learning_rate=0.0003 target_lag=100 "random_binary_probs=(0.5,0.05)" \
  exploration_epsilon=0.2 exploration_mix=0.2 exploration_steps=0 learning_starts=0 > $out/log.txt 2>&1
OMP_NUM_THREADS=1 python benchmarks/checkpoint_test.py $out/qtopt --seed 1 --ensemble 10000
