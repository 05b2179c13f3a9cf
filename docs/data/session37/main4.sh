#!/bin/bash
# the main job's argv at seeds 0-3, each timed (session 37: the recipe's snapshot ensemble)
export MINARI_DATASETS_PATH=runs/s37/minari
for s in 0 1 2 3; do
  start=$(date +%s)
  .venv/bin/q2opt train --env BinGrasp-v1 --variant q2r --timesteps 1000 --pretrain-episodes 200 \
    --pretrain-steps 500 --image-size 64 --seed $s --out runs/s37/main_s$s > runs/s37/main_s$s.log 2>&1
  echo "seed $s rc $? $(( $(date +%s) - start )) s" >> runs/s37/main4.times
done
