"""How busy the machine is, before and during a measurement (standard library only).

scripts/bench.sh runs `python3 benches/peers/hostload.py wait` before each of mopo-rex's own
measurements, and the peer scripts call `wait_idle()` before each of theirs, so both sides of a
ratio start on the same kind of quiet machine. `CpuMeter` tells afterwards how much of the
machine other processes took while a measurement ran.

BENCH_NO_WAIT=1 in the environment makes `wait_idle` return at once (after a 1-s reading of
the load), e.g. on a machine that a background job keeps busy.
"""
import json
import os
import sys
import time

# The idle test: 1-minute load average under LOAD_BELOW and the share of busy CPU time over a
# BUSY_WINDOW_S-second window under BUSY_BELOW_PCT; polled every POLL_S seconds, MAX_WAIT_S at most.
LOAD_BELOW = 1.2
BUSY_BELOW_PCT = 25.0
BUSY_WINDOW_S = 5.0
POLL_S = 25.0
MAX_WAIT_S = 600.0

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def load_1min():
    """The 1-minute load average."""
    with open("/proc/loadavg") as f:
        return float(f.read().split()[0])


def _cpu_jiffies():
    """(busy, idle) jiffies of all CPUs together since boot.

    Busy: user, nice, system, irq, softirq (guest time is already inside user); idle: idle and
    iowait. Steal time is neither: it is time the host gave to someone else.
    """
    with open("/proc/stat") as f:
        fields = f.readline().split()
    assert fields[0] == "cpu"
    user, nice, system, idle, iowait, irq, softirq = (int(v) for v in fields[1:8])
    return user + nice + system + irq + softirq, idle + iowait


def cpu_busy_pct(window_s=BUSY_WINDOW_S):
    """Share (%) of the machine's CPU time that was busy over the next `window_s` seconds."""
    busy0, idle0 = _cpu_jiffies()
    time.sleep(window_s)
    busy1, idle1 = _cpu_jiffies()
    total = (busy1 - busy0) + (idle1 - idle0)
    return 100.0 * (busy1 - busy0) / total if total > 0 else 0.0


def no_wait():
    return os.environ.get("BENCH_NO_WAIT", "0") not in ("", "0")


def wait_idle(max_wait_s=MAX_WAIT_S):
    """Block until the machine looks idle (or `max_wait_s` has passed).

    Returns a dict: load_1min_before, cpu_busy_pct_before (over the last window read),
    waited_s, and idle (whether the test passed; False after a timeout or under BENCH_NO_WAIT).
    """
    start = time.monotonic()
    if no_wait():
        busy = cpu_busy_pct(1.0)
        return {"load_1min_before": load_1min(), "cpu_busy_pct_before": round(busy, 1),
                "waited_s": 0, "idle": False, "wait_skipped": True}
    while True:
        busy = cpu_busy_pct()
        load = load_1min()
        waited = time.monotonic() - start
        quiet = load < LOAD_BELOW and busy < BUSY_BELOW_PCT
        if quiet or waited > max_wait_s:
            return {"load_1min_before": load, "cpu_busy_pct_before": round(busy, 1),
                    "waited_s": round(waited), "idle": quiet}
        time.sleep(POLL_S)


class CpuMeter:
    """Other processes' share of the machine's CPU between `start()` and `stop()`.

    The machine's busy CPU seconds over the interval, less this process's own (user + system,
    its threads included), over wall time × CPUs: 0 on an otherwise idle machine, 0.5 when
    something else kept one of two CPUs busy throughout.
    """

    def __init__(self):
        self.cpus = os.cpu_count() or 1
        self._start = None

    @staticmethod
    def _read():
        busy, _ = _cpu_jiffies()
        t = os.times()
        return busy / CLOCK_TICKS, t.user + t.system, time.perf_counter()

    def start(self):
        self._start = self._read()
        return self

    def stop(self):
        machine0, own0, wall0 = self._start
        machine1, own1, wall1 = self._read()
        wall = wall1 - wall0
        if wall <= 0:
            return 0.0
        foreign = (machine1 - machine0) - (own1 - own0)
        return round(max(0.0, foreign / (wall * self.cpus)), 3)


def annotate(result, before, meter_frac):
    """Adds the machine's state around one measurement to its result dict (the peers' JSON keys)."""
    result["foreign_cpu_frac_during"] = meter_frac
    result["load_1min_before"] = before["load_1min_before"]
    result["cpu_busy_pct_5s_before"] = before["cpu_busy_pct_before"]
    result["waited_s"] = before["waited_s"]
    result["idle_before"] = before["idle"]
    if before.get("wait_skipped"):
        result["idle_wait_skipped"] = True
    result["load_1min_after"] = load_1min()
    return result


if __name__ == "__main__":
    if sys.argv[1:] != ["wait"]:
        sys.exit("usage: python3 hostload.py wait")
    print(json.dumps(wait_idle()), file=sys.stderr)
