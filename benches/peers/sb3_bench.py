"""Stable-Baselines3's side of scripts/bench.sh's end-to-end ratio: SB3's SAC learning on
Gymnasium's HalfCheetah-v5, in env steps per second once learning has started, against
`mopo-rex train-demo` (README.md beside this file says how they match).

    python sb3_bench.py --threads N [--reps R] [--quick]

SB3's default SAC (MlpPolicy, 256-256 nets, buffer 1M, lr 3e-4, automatic entropy) with
learning_starts 1000; train_freq 1, gradient_steps 1 and batch_size 256, SB3's defaults, are
set explicitly. The clock runs from the callback at step 1000 to the one at step 6000: 5000 env
steps, each followed by one gradient step. Each repetition waits for an idle machine
(hostload.wait_idle) and builds a fresh model; the file holds the median over repetitions.
--quick starts learning at step 100 and times 200 steps (a smoke test: the figures mean
nothing). Writes $OUT/sb3_bench_t{N}.json ($OUT defaults to the current folder).
"""
import argparse
import json
import os
import statistics
import sys
import time

import gymnasium as gym
import stable_baselines3
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

sys.dont_write_bytecode = True  # no __pycache__ beside the scripts in the work tree
import hostload  # noqa: E402

ENV_ID = "HalfCheetah-v5"
HYPER = ("learning_rate", "buffer_size", "batch_size", "tau", "gamma", "ent_coef",
         "target_entropy", "train_freq", "gradient_steps", "target_update_interval",
         "learning_starts")


class Stopwatch(BaseCallback):
    """Reads the clock and the CPU meter when the step count reaches `start` and `end`."""

    def __init__(self, start, end):
        super().__init__()
        self.start, self.end = start, end
        self.t_start = self.t_end = None
        self.meter = hostload.CpuMeter()
        self.foreign = None

    def _on_step(self):
        if self.num_timesteps == self.start:
            self.meter.start()
            self.t_start = time.perf_counter()
        elif self.num_timesteps == self.end:
            self.t_end = time.perf_counter()
            self.foreign = self.meter.stop()
        return True


def one_run(seed, learning_starts, timed_steps):
    env = gym.make(ENV_ID)
    model = SAC("MlpPolicy", env, learning_starts=learning_starts, train_freq=1, gradient_steps=1,
                batch_size=256, seed=seed, verbose=0, device="cpu")
    watch = Stopwatch(learning_starts, learning_starts + timed_steps)
    t0 = time.perf_counter()
    model.learn(total_timesteps=learning_starts + timed_steps, callback=watch)
    total = time.perf_counter() - t0
    env.close()
    rate = timed_steps / (watch.t_end - watch.t_start)
    run = {"steps_per_s_after_learning_starts": rate, "ms_per_step": 1e3 / rate,
           "total_wall_s": total}
    return run, watch.foreign, model


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, required=True, help="torch.set_num_threads")
    ap.add_argument("--reps", type=int, default=3, help="repetitions")
    ap.add_argument("--quick", action="store_true", help="a few steps only (a smoke test)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    learning_starts, timed_steps = (100, 200) if args.quick else (1000, 5000)

    res = {"sb3": stable_baselines3.__version__, "torch": torch.__version__,
           "gymnasium": gym.__version__, "env": ENV_ID, "threads_arg": str(args.threads),
           "torch_threads": torch.get_num_threads(), "learning_starts": learning_starts,
           "timed_env_steps": timed_steps, "quick": args.quick, "runs": []}
    model = None
    for rep in range(args.reps):
        before = hostload.wait_idle()
        run, foreign, model = one_run(rep, learning_starts, timed_steps)
        res["runs"].append(hostload.annotate(run, before, foreign))
        print(rep, json.dumps(run), flush=True)
    res["median_steps_per_s"] = statistics.median(
        r["steps_per_s_after_learning_starts"] for r in res["runs"])
    if model is not None:
        res["policy"] = str(model.policy)
        res["hyper"] = {k: str(getattr(model, k)) for k in HYPER}

    path = os.path.join(os.environ.get("OUT", "."), f"sb3_bench_t{args.threads}.json")
    with open(path, "w") as f:
        json.dump(res, f, indent=1)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
