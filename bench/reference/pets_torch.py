#!/usr/bin/env python3
"""The computations `skyhook bench planner` and `skyhook bench model` time, written plainly in
PyTorch: the reference Skyhook's figures are compared with (`just bench-compare`).

Same shapes as Skyhook's paper configuration: an ensemble of 5 Gaussian MLPs, 4 hidden layers
of 200 swish units, input = state (3) + action (3) + 8 history steps of (state, action) + a 1-D
latent z = 55 columns, output = mean and log-variance of the state change (3 + 3). The CEM is
the paper's (horizon 5, 50 samples, 10 elites, 3 iterations) with PETS' 20 particles (TS-inf:
particle p stays with member p mod 5, its own z, sampled next states), the weighted-L1 cost,
actions clipped to +-0.8 m/s. As in Skyhook's planner, the history columns of each step are
rebuilt from the rollout; unlike it, nothing is folded: every column is multiplied (this is
the plain script a researcher would write). Weights are random: times do not depend on them.

Prints `torch.<name>: <value> <unit>` lines, the format of `skyhook bench`.
Run: python3 bench/reference/pets_torch.py [--threads N] [--plans N]
"""

import argparse
import time

import torch
import torch.nn.functional as F

STATE, ACTION, HISTORY, LATENT = 3, 3, 8, 1
IN = (STATE + ACTION) * (1 + HISTORY) + LATENT
OUT = 2 * STATE


def figure(name, value, unit):
    print(f"torch.{name}: {value:.3f} {unit}", flush=True)


def percentile(sorted_values, p):
    rank = round(p / 100 * (len(sorted_values) - 1))
    return sorted_values[min(rank, len(sorted_values) - 1)]


class Ensemble(torch.nn.Module):
    """`members` MLPs as batched products: weights [members, d_in, d_out]."""

    def __init__(self, members=5, hidden=200, layers=4, d_in=IN, d_out=OUT):
        super().__init__()
        dims = [d_in] + [hidden] * layers + [d_out]
        self.weights = torch.nn.ParameterList(
            torch.nn.Parameter(torch.randn(members, a, b) / a**0.5) for a, b in zip(dims, dims[1:])
        )
        self.biases = torch.nn.ParameterList(
            torch.nn.Parameter(torch.zeros(members, 1, b)) for b in dims[1:]
        )
        self.max_logvar = torch.nn.Parameter(torch.full((members, 1, STATE), 0.5))
        self.min_logvar = torch.nn.Parameter(torch.full((members, 1, STATE), -10.0))

    def forward(self, x):  # x: [members, rows, d_in]
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            if i + 1 < len(self.weights):
                x = F.silu(x)
        mean, raw = x[..., :STATE], x[..., STATE:]
        logvar = self.max_logvar - F.softplus(self.max_logvar - raw)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar


def weighted_l1(states, goal):
    # 1/std of the authors' data per (u, v, area), as Skyhook's cost.
    weights = torch.tensor([1 / 0.2, 1 / 0.2, 1 / 0.01])
    return ((states - goal).abs() * weights).sum(-1)


@torch.no_grad()
def cem_plan(net, members, start_row, goals, z_mean, z_std, horizon=5, samples=50, elites=10,
             iterations=3, particles=20, bound=0.8, init_std=0.4, sample_next=True):
    per_member = particles // members
    rows = samples * per_member
    z = (z_mean + z_std * torch.randn(members, 1, per_member, LATENT)).expand(
        members, samples, per_member, LATENT).reshape(members, rows, LATENT)
    noise = torch.randn(members, 1, per_member, horizon, STATE).expand(
        members, samples, per_member, horizon, STATE).reshape(members, rows, horizon, STATE)
    mean = torch.zeros(horizon, ACTION)
    std = torch.full((horizon, ACTION), init_std)
    for _ in range(iterations):
        actions = (mean + std * torch.randn(samples, horizon, ACTION)).clamp(-bound, bound)
        per_row = actions.repeat_interleave(per_member, 0)  # [rows, horizon, 3]
        cond = start_row.expand(members, rows, start_row.shape[-1]).clone()
        cost = torch.zeros(members, rows)
        for t in range(horizon):
            cond[..., STATE:STATE + ACTION] = per_row[:, t]
            mu, logvar = net(torch.cat([cond, z], -1))
            nxt = cond[..., :STATE] + mu
            if sample_next:
                nxt = nxt + (0.5 * logvar).exp() * noise[:, :, t]
            nxt[..., :2] = nxt[..., :2].clamp(0, 1)
            nxt[..., 2] = nxt[..., 2].clamp(min=0)
            cost += weighted_l1(nxt, goals[t])
            if HISTORY:
                # Slot 0 becomes (s_t, a_t), the oldest slot drops out.
                cond = torch.cat([nxt, torch.zeros_like(nxt), cond[..., :-(STATE + ACTION)]], -1)
            else:
                cond = torch.cat([nxt, torch.zeros_like(nxt)], -1)
        per_sample = cost.view(members, samples, per_member).mean((0, 2))
        best = per_sample.argsort()[:elites]
        mean, std = actions[best].mean(0), actions[best].std(0)
    return mean[0]


def time_plans(plans, **kw):
    times = []
    for i in range(plans + 3):
        t = time.perf_counter()
        cem_plan(**kw)
        if i >= 3:
            times.append((time.perf_counter() - t) * 1e3)
    return sorted(times)


def gaussian_nll(mu, logvar, target):
    return 0.5 * (((mu - target) ** 2) * (-logvar).exp() + logvar).sum(-1)


def train_throughput(net, members, steps=60, batch=256, tasks=2, transitions=4000):
    """Meta-training steps as Skyhook's: each member draws its own bootstrap batch of 256 rows
    from the data set, each row's z from its task's q (reparameterised); Gaussian NLL plus the
    tasks' KL; Adam over the network and the task posteriors."""
    q_mean = torch.zeros(tasks, LATENT, requires_grad=True)
    q_logstd = torch.zeros(tasks, LATENT, requires_grad=True)
    opt = torch.optim.Adam(list(net.parameters()) + [q_mean, q_logstd], lr=1e-3)
    data_x = torch.randn(transitions, IN - LATENT)
    data_y = torch.randn(transitions, STATE)
    data_task = torch.randint(0, tasks, (transitions,))
    times = []
    for i in range(steps + 5):
        t = time.perf_counter()
        rows = torch.randint(0, transitions, (members, batch))
        x, y, task = data_x[rows], data_y[rows], data_task[rows]
        z = q_mean[task] + q_logstd[task].exp() * torch.randn(members, batch, LATENT)
        mu, logvar = net(torch.cat([x, z], -1))
        kl = (0.5 * (q_logstd.exp() ** 2 + q_mean ** 2 - 1) - q_logstd).sum()
        loss = gaussian_nll(mu, logvar, y).mean() + kl / (members * batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i >= 5:
            times.append(time.perf_counter() - t)
    times.sort()
    return members * batch / percentile(times, 50)


def test_time_step_ms(net, members, n, steps=20):
    """One Adam step of test-time inference: q(z) = N(mu, sigma) over n transitions, the
    network frozen."""
    for p in net.parameters():
        p.requires_grad_(False)
    mean = torch.zeros(LATENT, requires_grad=True)
    logstd = torch.zeros(LATENT, requires_grad=True)
    opt = torch.optim.Adam([mean, logstd], lr=1e-2)
    x = torch.randn(members, n, IN - LATENT)
    y = torch.randn(members, n, STATE)
    times = []
    for i in range(steps + 3):
        t = time.perf_counter()
        z = mean + logstd.exp() * torch.randn(members, n, LATENT)
        mu, logvar = net(torch.cat([x, z], -1))
        kl = (0.5 * (logstd.exp() ** 2 + mean ** 2 - 1) - logstd).sum()
        loss = gaussian_nll(mu, logvar, y).mean() + kl / n
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i >= 3:
            times.append((time.perf_counter() - t) * 1e3)
    for p in net.parameters():
        p.requires_grad_(True)
    times.sort()
    return percentile(times, 50)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--plans", type=int, default=100, help="plans to time")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch.version: {torch.__version__} ({args.threads} threads)", flush=True)

    members = 5
    net = Ensemble(members)
    start_row = torch.rand(1, 1, IN - LATENT) * 0.5
    goals = torch.rand(5, STATE) * 0.5
    common = dict(start_row=start_row, goals=goals, z_mean=0.5, z_std=0.2)
    times = time_plans(args.plans, net=net, members=members, **common)
    figure("planner.cem.plan_p50", percentile(times, 50), "ms")
    figure("planner.cem.plan_p99", percentile(times, 99), "ms")

    one = Ensemble(members=1, layers=3)
    times = time_plans(args.plans, net=one, members=1, particles=1, sample_next=False, **common)
    figure("planner.cem.one_network.plan_p50", percentile(times, 50), "ms")
    figure("planner.cem.one_network.plan_p99", percentile(times, 99), "ms")

    figure("model.train.throughput_p50", train_throughput(net, members),
           "member-rows/s (5 members x 256 rows per Adam step)")
    for n in (50, 200, 1000):
        figure(f"model.test_time_step.{n}_p50", test_time_step_ms(net, members, n), "ms")


if __name__ == "__main__":
    main()
