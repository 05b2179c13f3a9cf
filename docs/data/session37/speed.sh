#!/bin/bash
# env steps and env steps/s (over the csv's last 20 rows) of each running 50k run
for f in runs/repro/train/*/seed*/*/logs/progress.csv; do
  python3 - "$f" <<'PY'
import csv, sys
rows = list(csv.DictReader(open(sys.argv[1])))
if len(rows) > 21:
    a, b = rows[-21], rows[-1]
    t = lambda r: float(r["time/time_elapsed"]); n = lambda r: int(r["time/total_timesteps"])
    print(sys.argv[1].split("/logs")[0], n(b), f"{(n(b)-n(a))/(t(b)-t(a)):.2f} steps/s",
          "success", b.get("rollout/success_rate"))
PY
done
