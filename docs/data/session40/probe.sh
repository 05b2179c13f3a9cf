#!/bin/bash
# Session 40's probe (session 39's, writing to runs/s40, with EXTRA learn_bingrasp args): the recipe's run (reproduce.py's argv, checkpoints every 5000) of VARIANT
# (default qtopt) for TIMESTEPS env steps (default 10000) with one change, then close_anatomy.
# usage: probe.sh TAG SEED [KEY=VALUE ...]   (extra Q2Opt settings; later keys win)
tag=$1; seed=$2; shift 2
v=${VARIANT:-qtopt}
out=runs/s40/${tag}_s${seed}
[ "$v" != qtopt ] && out=runs/s40/${v}_${tag}_s${seed}
mkdir -p "$out"
echo "$(date) start $v $tag s$seed $*" >> runs/s40/chain.log
OMP_NUM_THREADS=1 .venv/bin/python benchmarks/learn_bingrasp.py --env BinGrasp-v1 --variants "$v" \
  --seed "$seed" --timesteps "${TIMESTEPS:-10000}" --image-size 64 --obs-mode rgb_wrist_proprio --eval-freq 2500 \
  --eval-episodes 20 --test-episodes 100 --threads 1 --no-progress --out "$out" --checkpoint-freq 5000 \
  --resume ${EXTRA} --pretrain q2opt-recipe/bingrasp_rgb_wrist_proprio_64px_scripted2000_eps20_s0_c14d3dbb-v0 \
  --pretrain-steps "${PRETRAIN_STEPS:-1000}" --data-path runs/repro10k/datasets \
  --set kappa=1.0 learning_rate=0.001 target_lag=100 "random_binary_probs=(0.5,0.05)" \
  exploration_epsilon=0.2 exploration_mix=0.2 exploration_steps=0 learning_starts=0 "$@" \
  > "$out/log.txt" 2>&1
echo "$(date) trained $v $tag s$seed rc $?" >> runs/s40/chain.log
OMP_NUM_THREADS=1 .venv/bin/python benchmarks/close_anatomy.py "$out/$v/model.zip" \
  --scripted-seeds --episodes 100 --csv "$out/close_anatomy.csv" > "$out/close_anatomy.txt" 2>&1
echo "$(date) end $v $tag s$seed rc $?" >> runs/s40/chain.log
