"""Run a training job's safety follow-up again (its csv was a stale copy): argv job.json."""

import importlib.util
import json
import os
import sys
from pathlib import Path

spec_ = importlib.util.spec_from_file_location("reproduce", "benchmarks/reproduce.py")
reproduce = importlib.util.module_from_spec(spec_)
sys.modules["reproduce"] = reproduce
spec_.loader.exec_module(reproduce)
job = Path(sys.argv[1]).resolve()
for then in json.loads(job.read_text())["then"]:
    if then["kind"] == "safety":
        os.chdir(job.parent / then["folder"])
        reproduce.work_safety(then)
