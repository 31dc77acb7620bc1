"""Run every benchmark in this folder, one after another (``make bench``)."""

import pathlib
import subprocess
import sys

here = pathlib.Path(__file__).parent
# tune_recipe.py is a search of many training runs into a study, not a measurement: it runs on its own.
skipped = ("run_all.py", "tune_recipe.py")
scripts = sorted(p for p in here.glob("*.py") if not p.name.startswith("_") and p.name not in skipped)
failed = []
for script in scripts:
    print(f"\n=== {script.name} ===", flush=True)
    if subprocess.call([sys.executable, str(script)], cwd=here) != 0:
        failed.append(script.name)
if failed:
    sys.exit(f"benchmarks failed: {', '.join(failed)}")
