"""Run ``python -m moomins.train`` once per job inside ONE interpreter (a test helper).

Starting Python, numpy, OpenCV and Hydra costs about a second per process; running each job
with ``runpy.run_module(..., run_name="__main__")`` executes exactly what ``python -m`` runs
(argv, Hydra composition, the entry point's error handling, ``sys.exit``) for a fraction of it.

    python cli_driver.py JOBS.json RESULTS.json

JOBS.json: a list of {"name", "argv"}; RESULTS.json gets {name: {"code", "stderr"}}. An
exception escaping the entry point is recorded with its traceback, as Python would print it.
"""

from __future__ import annotations

import contextlib
import io
import json
import runpy
import sys
import traceback


def run_job(argv: list[str]) -> tuple[int, str]:
    stderr, stdout = io.StringIO(), io.StringIO()
    code = 0
    with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(stdout):
        sys.argv = ["python -m moomins.train", *argv]
        try:
            runpy.run_module("moomins.train", run_name="__main__", alter_sys=True)
        except SystemExit as exit_:
            code = exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 1)
        except BaseException:  # what the interpreter would print before exiting with 1
            traceback.print_exc(file=stderr)
            code = 1
    return code, stderr.getvalue()


def main() -> None:
    jobs_path, results_path = sys.argv[1], sys.argv[2]
    with open(jobs_path) as stream:
        jobs = json.load(stream)
    results = {}
    for job in jobs:
        code, stderr = run_job(job["argv"])
        results[job["name"]] = {"code": code, "stderr": stderr}
    with open(results_path, "w") as stream:
        json.dump(results, stream)


if __name__ == "__main__":
    main()
