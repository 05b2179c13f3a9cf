#!/bin/bash
# usage: runs/s33/online.sh NAME SEED [extra --set pairs...]
name=$1; seed=$2; shift 2
OMP_NUM_THREADS=1 exec .venv/bin/python benchmarks/learn_bingrasp.py --env BinGrasp-v1 --variants q2f --seed $seed --timesteps 10000 --image-size 64 --obs-mode rgb_wrist_proprio --eval-freq 2500 --eval-episodes 20 --test-episodes 100 --threads 1 --no-progress --checkpoint-freq 5000 --resume --pretrain q2opt-recipe/bingrasp_rgb_wrist_proprio_64px_scripted2000_eps20_s0_c14d3dbb-v0 --pretrain-steps 1000 --data-path runs/repro10k/datasets --keep-replay --set kappa=1.0 learning_rate=0.001 target_lag=100 'random_binary_probs=(0.5,0.05)' exploration_epsilon=0.2 exploration_mix=0.2 exploration_steps=0 learning_starts=0 "$@" --out runs/s33/${name}_s${seed}
