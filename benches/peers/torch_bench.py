"""PyTorch's side of three of scripts/bench.sh's ratios (float32, CPU): the SAC update, the
dynamics ensemble's train step, and 50,000-row inference through the ensemble with MOPO's
sampling and penalty, the workloads that `mopo-rex bench sac` and `mopo-rex bench ensemble`
time (README.md beside this file says how they match).

    python torch_bench.py --threads N [--which sac,dyn,inf] [--reps R] [--quick]

Each repetition waits for an idle machine (hostload.wait_idle), builds fresh networks and times
every iteration with perf_counter; a repetition reports the median (and spread) of its
iterations, and the file the median over the repetitions. --quick runs a few iterations of each,
to check the installation (the figures mean nothing). Writes $OUT/torch_bench_t{N}.json ($OUT
defaults to the current folder).
"""
import argparse
import json
import math
import os
import statistics
import sys
import time

import torch
from torch import nn
from torch.nn import functional as F

sys.dont_write_bytecode = True  # no __pycache__ beside the scripts in the work tree
import hostload  # noqa: E402

OBS, ACT = 17, 6  # HalfCheetah's observation and action sizes
BATCH = 256

# (timed, untimed first) iterations of each case, and the inference pass's rows.
FULL = {"sac": (2000, 200), "dyn": (2000, 200), "inf": (10, 2), "inf_rows": 50_000}
QUICK = {"sac": (20, 2), "dyn": (20, 2), "inf": (2, 1), "inf_rows": 5_000}


def spread(seconds):
    """Median, mean, p10 and p90 of per-iteration times, in ms."""
    s = sorted(seconds)
    n = len(s)
    return {"median_ms": statistics.median(s) * 1e3, "mean_ms": statistics.fmean(s) * 1e3,
            "p10_ms": s[n // 10] * 1e3, "p90_ms": s[(9 * n) // 10] * 1e3, "timed": n}


# ------------------------------------------------------------------------------------------
# SAC, as CleanRL's sac_continuous_action.py writes it: tanh-squashed Gaussian actor with a
# tanh-bounded log std, twin Q critics with target copies, learned temperature; one critic,
# one actor and one temperature step per update (policy_frequency 1), Polyak after each.

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
GAMMA, TAU, LR = 0.99, 0.005, 3e-4


def relu_mlp(*sizes):
    """Linear layers of the given widths with ReLU between them (none after the last)."""
    layers = []
    for i in range(len(sizes) - 1):
        if i:
            layers.append(nn.ReLU())
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
    return nn.Sequential(*layers)


class Critic(nn.Module):
    def __init__(self):
        super().__init__()
        self.q = relu_mlp(OBS + ACT, 256, 256, 1)

    def forward(self, obs, act):
        return self.q(torch.cat((obs, act), dim=1))


class SquashedGaussianActor(nn.Module):
    def __init__(self):
        super().__init__()
        self.trunk = nn.Sequential(relu_mlp(OBS, 256, 256), nn.ReLU())
        self.mu = nn.Linear(256, ACT)
        self.log_std = nn.Linear(256, ACT)
        # HalfCheetah's actions lie in [-1, 1]: scale 1, offset 0 (kept as CleanRL keeps them).
        self.register_buffer("scale", torch.ones(ACT))
        self.register_buffer("offset", torch.zeros(ACT))

    def forward(self, obs):
        """(sampled action, its log-probability (B, 1), deterministic action)."""
        h = self.trunk(obs)
        mu = self.mu(h)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(self.log_std(h)) + 1)
        dist = torch.distributions.Normal(mu, log_std.exp())
        u = dist.rsample()
        squashed = torch.tanh(u)
        logp = dist.log_prob(u) - torch.log(self.scale * (1 - squashed.pow(2)) + 1e-6)
        return (squashed * self.scale + self.offset, logp.sum(1, keepdim=True),
                torch.tanh(mu) * self.scale + self.offset)


def bench_sac(timed, untimed, rows=100_000):
    g = torch.Generator().manual_seed(0)
    # A replay buffer of random transitions (1 % terminal).
    buf_obs = torch.randn(rows, OBS, generator=g)
    buf_act = torch.rand(rows, ACT, generator=g) * 2 - 1
    buf_rew = torch.randn(rows, generator=g)
    buf_next = torch.randn(rows, OBS, generator=g)
    buf_done = (torch.rand(rows, generator=g) < 0.01).float()

    actor = SquashedGaussianActor()
    q1, q2, q1_targ, q2_targ = Critic(), Critic(), Critic(), Critic()
    q1_targ.load_state_dict(q1.state_dict())
    q2_targ.load_state_dict(q2.state_dict())
    critic_opt = torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=LR)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=LR)
    log_alpha = torch.zeros(1, requires_grad=True)
    alpha_opt = torch.optim.Adam([log_alpha], lr=LR)
    alpha = log_alpha.exp().item()
    target_entropy = -float(ACT)
    pairs = [*zip(q1.parameters(), q1_targ.parameters()), *zip(q2.parameters(), q2_targ.parameters())]

    times = []
    for it in range(untimed + timed):
        t0 = time.perf_counter()
        i = torch.randint(0, rows, (BATCH,))
        obs, act, rew, nxt, done = buf_obs[i], buf_act[i], buf_rew[i], buf_next[i], buf_done[i]
        # Critics towards the soft Bellman target.
        with torch.no_grad():
            next_act, next_logp, _ = actor(nxt)
            soft_q = torch.min(q1_targ(nxt, next_act), q2_targ(nxt, next_act)) - alpha * next_logp
            target = rew.flatten() + (1 - done.flatten()) * GAMMA * soft_q.view(-1)
        critic_loss = F.mse_loss(q1(obs, act).view(-1), target) + F.mse_loss(q2(obs, act).view(-1), target)
        critic_opt.zero_grad()
        critic_loss.backward()
        critic_opt.step()
        # Actor against the smaller critic.
        pi, logp, _ = actor(obs)
        actor_loss = (alpha * logp - torch.min(q1(obs, pi), q2(obs, pi))).mean()
        actor_opt.zero_grad()
        actor_loss.backward()
        actor_opt.step()
        # Temperature towards the target entropy, on a fresh sample.
        with torch.no_grad():
            _, logp, _ = actor(obs)
        alpha_loss = (-log_alpha.exp() * (logp + target_entropy)).mean()
        alpha_opt.zero_grad()
        alpha_loss.backward()
        alpha_opt.step()
        alpha = log_alpha.exp().item()
        # Polyak averaging of both target critics.
        with torch.no_grad():
            for p, p_targ in pairs:
                p_targ.copy_(TAU * p + (1 - TAU) * p_targ)
        if it >= untimed:
            times.append(time.perf_counter() - t0)
    return spread(times)


# ------------------------------------------------------------------------------------------
# The dynamics model: MOPO's (and MBPO's) probabilistic ensemble, batched over the members as
# mbrl-lib does: 7 members, 4 hidden layers of 200 with swish, a Gaussian head (mean and log
# variance of the next-observation change and the reward) with learned soft log-variance bounds.

MEMBERS, HIDDEN, DEPTH = 7, 200, 4
IN_DIM, OUT_DIM = OBS + ACT, OBS + 1
# L2 decay of each layer's weights (tf.nn.l2_loss, sum(w²)/2), input layer first, as in MOPO.
DECAYS = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
LOGVAR_MIN0, LOGVAR_MAX0 = -10.0, 0.5  # initial log-variance bounds (learned)
PENALTY_COEF = 1.0  # MOPO's λ in r - λ·u(s, a)


class MemberwiseLinear(nn.Module):
    """One dense layer per member, applied to (members, rows, fan_in) at once."""

    def __init__(self, fan_in, fan_out):
        super().__init__()
        std = 1 / (2 * math.sqrt(fan_in))  # mbrl-lib's truncated-normal initialisation
        w = torch.empty(MEMBERS, fan_in, fan_out)
        nn.init.trunc_normal_(w, std=std, a=-2 * std, b=2 * std)
        self.weight = nn.Parameter(w)
        self.bias = nn.Parameter(torch.zeros(MEMBERS, 1, fan_out))

    def forward(self, x):
        return torch.matmul(x, self.weight) + self.bias


class ProbabilisticEnsemble(nn.Module):
    def __init__(self):
        super().__init__()
        widths = [IN_DIM] + [HIDDEN] * DEPTH + [2 * OUT_DIM]
        self.layers = nn.ModuleList(MemberwiseLinear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.logvar_min = nn.Parameter(torch.full((1, OUT_DIM), LOGVAR_MIN0))
        self.logvar_max = nn.Parameter(torch.full((1, OUT_DIM), LOGVAR_MAX0))

    def forward(self, x):
        """(mean, bounded log variance), each (members, rows, OUT_DIM)."""
        *hidden, head = self.layers
        for layer in hidden:
            x = F.silu(layer(x))
        out = head(x)
        mean, logvar = out[..., :OUT_DIM], out[..., OUT_DIM:]
        logvar = self.logvar_max - F.softplus(self.logvar_max - logvar)
        logvar = self.logvar_min + F.softplus(logvar - self.logvar_min)
        return mean, logvar

    def loss(self, x, y):
        """Gaussian NLL (each member's mean over its batch, summed over members), the bounds'
        0.01 regulariser and the per-layer weight decay."""
        mean, logvar = self(x)
        nll = ((mean - y).pow(2) * torch.exp(-logvar) + logvar).mean(dim=(1, 2)).sum()
        bounds = 0.01 * (self.logvar_max.sum() - self.logvar_min.sum())
        decay = sum(c * 0.5 * layer.weight.pow(2).sum() for c, layer in zip(DECAYS, self.layers))
        return nll + bounds + decay


def bench_dyn(timed, untimed, rows=200_000):
    g = torch.Generator().manual_seed(0)
    inputs = torch.randn(rows, IN_DIM, generator=g)
    targets = torch.randn(rows, OUT_DIM, generator=g)
    model = ProbabilisticEnsemble()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    times = []
    for it in range(untimed + timed):
        t0 = time.perf_counter()
        i = torch.randint(0, rows, (MEMBERS, BATCH))  # each member its own (bootstrap) batch
        loss = model.loss(inputs[i], targets[i])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if it >= untimed:
            times.append(time.perf_counter() - t0)
    return spread(times)


def bench_inf(timed, untimed, rows):
    """One MOPO rollout step over `rows` states: every member's forward pass on every row, then
    a sample from a random member per row, the penalty max_m ‖σ_m‖ over the members and the
    penalised reward and next observation."""
    g = torch.Generator().manual_seed(0)
    model = ProbabilisticEnsemble()
    x = torch.randn(rows, IN_DIM, generator=g)
    forward, full = [], []
    with torch.no_grad():
        for it in range(untimed + timed):
            t0 = time.perf_counter()
            mean, logvar = model(x.unsqueeze(0).expand(MEMBERS, rows, IN_DIM))
            t1 = time.perf_counter()
            std = torch.exp(0.5 * logvar)
            sample = mean + torch.randn_like(mean) * std
            member = torch.randint(0, MEMBERS, (rows,))
            picked = sample[member, torch.arange(rows)]
            penalty = torch.linalg.vector_norm(std[..., :OBS], dim=2).amax(dim=0)
            reward = picked[:, -1] - PENALTY_COEF * penalty
            next_obs = x[:, :OBS] + picked[:, :OBS]
            t2 = time.perf_counter()
            del reward, next_obs
            if it >= untimed:
                forward.append(t1 - t0)
                full.append(t2 - t0)
    return {"forward_median_ms": statistics.median(forward) * 1e3,
            "forward_plus_mopo_sample_penalty_median_ms": statistics.median(full) * 1e3,
            "n_calls": timed, "rows": rows}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, required=True, help="torch.set_num_threads")
    ap.add_argument("--which", default="sac,dyn,inf", help="comma-separated: sac, dyn, inf")
    ap.add_argument("--reps", type=int, default=3, help="repetitions of each case")
    ap.add_argument("--quick", action="store_true", help="a few iterations only (a smoke test)")
    args = ap.parse_args()
    which = [w for w in args.which.split(",") if w]
    unknown = set(which) - {"sac", "dyn", "inf"}
    if unknown:
        ap.error(f"unknown case(s) {sorted(unknown)}")
    torch.set_num_threads(args.threads)
    torch.set_default_dtype(torch.float32)
    counts = QUICK if args.quick else FULL

    res = {"torch": torch.__version__, "threads": torch.get_num_threads(),
           "interop_threads": torch.get_num_interop_threads(),
           "mkldnn": torch.backends.mkldnn.is_available(),
           "config": torch.__config__.show().splitlines()[:12], "quick": args.quick}
    cases = {"sac": lambda: bench_sac(*counts["sac"]),
             "dyn": lambda: bench_dyn(*counts["dyn"]),
             "inf": lambda: bench_inf(*counts["inf"], counts["inf_rows"])}
    for name in ("sac", "dyn", "inf"):
        if name not in which:
            continue
        runs = []
        for rep in range(args.reps):
            before = hostload.wait_idle()
            torch.manual_seed(rep)
            meter = hostload.CpuMeter().start()
            run = cases[name]()
            runs.append(hostload.annotate(run, before, meter.stop()))
            print(name, rep, json.dumps(run), flush=True)
        if name == "inf":
            summary = {"runs": runs,
                       "median_of_reps_ms": statistics.median(r["forward_median_ms"] for r in runs),
                       "full_median_of_reps_ms": statistics.median(
                           r["forward_plus_mopo_sample_penalty_median_ms"] for r in runs)}
        else:
            summary = {"runs": runs,
                       "median_of_reps_ms": statistics.median(r["median_ms"] for r in runs),
                       "mean_of_reps_mean_ms": statistics.median(r["mean_ms"] for r in runs)}
        res[name] = summary

    path = os.path.join(os.environ.get("OUT", "."), f"torch_bench_t{args.threads}.json")
    with open(path, "w") as f:
        json.dump(res, f, indent=1)
    print(json.dumps({k: v for k, v in res.items() if k != "config"}, indent=1))


if __name__ == "__main__":
    main()
