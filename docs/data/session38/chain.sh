#!/bin/bash
# when reproduce process $1 ends, run `reproduce.py variants --seeds $2 --variants $3` on that core
while kill -0 "$1" 2>/dev/null; do sleep 30; done
echo "$(date) start $3 seed $2" >> runs/s38/chain.log
OMP_NUM_THREADS=1 .venv/bin/python benchmarks/reproduce.py variants --seeds "$2" --variants "$3" \
  --out runs/repro --data-path runs/repro10k/datasets --jobs 1 >> "runs/repro/$3_s$2.log" 2>&1
echo "$(date) end $3 seed $2 rc $?" >> runs/s38/chain.log
