"""Run inside a private network namespace (loopback only): phases of `online-lmn serve` + `lmn-replay` as separate
processes over udp_multicast. Used by tests/test_multiprocess.py; never sends off the machine.

    python tests/netns_helper.py SPEC.json RESULT.json

SPEC: {"phases": [{"serve": [args...], "replay": [args...], "record": path, "expect_ticks": n}, ...]}
"""

import json
import os
import signal
import subprocess
import sys
import time


def wait_for_line(proc, needle, timeout):
    deadline = time.monotonic() + timeout
    lines = []
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            if proc.poll() is not None:
                break
            continue
        lines.append(line)
        if needle in line:
            return True, lines
    return False, lines


def count_rows(path):
    try:
        with open(path, encoding="utf-8") as fh:
            return max(sum(1 for _ in fh) - 1, 0)
    except FileNotFoundError:
        return 0


def main():
    spec = json.load(open(sys.argv[1]))
    results = []
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for phase in spec["phases"]:
        serve = subprocess.Popen([sys.executable, "-m", "online_lmn", *phase["serve"]], stderr=subprocess.PIPE,
                                 stdout=subprocess.PIPE, text=True, env=env)
        ok, lines = wait_for_line(serve, "serving on", 60)
        res = {"serving": ok, "serve_stderr_head": lines}
        if ok:
            rep = subprocess.run([sys.executable, "-m", "replay", *phase["replay"]], capture_output=True, text=True,
                                 timeout=300, env=env)
            res["replay_rc"] = rep.returncode
            res["replay_stdout"] = rep.stdout
            res["replay_stderr"] = rep.stderr[-2000:]
            deadline = time.monotonic() + 30
            while count_rows(phase["record"]) < phase["expect_ticks"] and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.3)  # frames still in flight would show up as extra ticks: let them arrive
        serve.send_signal(signal.SIGTERM)
        try:
            out, err = serve.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            serve.kill()
            out, err = serve.communicate()
        res.update(serve_rc=serve.returncode, serve_stderr_tail=err[-3000:], rows=count_rows(phase["record"]))
        results.append(res)
    json.dump(results, open(sys.argv[2], "w"), indent=1)


if __name__ == "__main__":
    main()
