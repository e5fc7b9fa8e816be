#!/usr/bin/env python3
"""The mnist-star4 network in PyTorch, timed on the bench's workloads: a yardstick for
`mapswarm bench` on the machine at hand (docs/PERFORMANCE.md, issue #17 compares the two).

The same layers, widths and per-step order as `server/brain` (encoders V and G1, the memory
LSTM F, the star library {H_k, H̄_k} with each distinct neighbour projected once and the
own-state projection once per robot, or Complete-⟨N⟩'s cell H over every other robot and
its W over the N − 1 slots, the heads C and G2), on random weights of those shapes. Only the network runs here: the views, positions and star graphs are drawn at
random (positions uniform on a 28 × 28 map, range 10 px, degree capped at δ = 4, as the
bench's MNIST world), so the robots' world — sensing, motion, who hears whom — that
`mapswarm bench` times with the network costs PyTorch nothing. Every random choice takes
--seed.

    pip install torch==2.15.0
    python3 scripts/torch-reference.py --threads 2 --out torch-reference.json [--compile]
"""

import argparse
import json
import platform
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

VIEW, VISUAL, GOAL, HIDDEN, GOAL_HIDDEN, CLASSES, CELLS, DELTA = 16, 64, 32, 128, 32, 10, 49, 4
MAP, RANGE = 28.0, 10.0


class Mlp(nn.Module):
    def __init__(self, d_in, hidden, d_out, relu_out=False):
        super().__init__()
        self.fc1, self.fc2, self.relu_out = nn.Linear(d_in, hidden), nn.Linear(hidden, d_out), relu_out

    def forward(self, x):
        y = self.fc2(F.relu(self.fc1(x)))
        return F.relu(y) if self.relu_out else y


class Cell(nn.Module):
    """An LSTM cell as `server/brain/lstm.rs`: gates [i, f, g, o] = input(x) + recurrent(h)."""

    def __init__(self, d_in, hidden):
        super().__init__()
        self.input, self.recurrent = nn.Linear(d_in, 4 * hidden), nn.Linear(hidden, 4 * hidden, bias=False)

    @staticmethod
    def update(gates, c):
        i, f, g, o = gates.chunk(4, -1)
        c2 = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        return torch.sigmoid(o) * torch.tanh(c2), c2


class Complete(nn.Module):
    """Complete-⟨N⟩ (`CompleteFusion`): m̂ = m + W·[H(m_j1; m_i, w_i); …; H(m_j(N−1); m_i, w_i)],
    every other robot of the map in robot order, each robot's projection computed once."""

    def __init__(self, robots):
        super().__init__()
        self.cell, self.fuse = Cell(HIDDEN, HIDDEN), nn.Linear((robots - 1) * HIDDEN, HIDDEN)

    def forward(self, m, w, others):
        rows, slots = others.shape
        proj = self.cell.input(m)[others]  # [rows, N − 1, 4·hidden]
        gates = proj + self.cell.recurrent(m).unsqueeze(1)
        h, _ = Cell.update(gates, w.unsqueeze(1))
        return m + self.fuse(h.reshape(rows, slots * HIDDEN))


def complete_others(maps, robots):
    """Row i's N − 1 slots: the other robots of its map, in robot order."""
    j = torch.arange(robots - 1)
    i = torch.arange(robots).unsqueeze(1)
    within = j + (j >= i).long()  # [robots, robots − 1]: skip i itself
    base = (torch.arange(maps) * robots).view(maps, 1, 1)
    return (within.unsqueeze(0) + base).view(maps * robots, robots - 1)


class Brain(nn.Module):
    def __init__(self, complete_robots=None):
        super().__init__()
        self.complete = Complete(complete_robots) if complete_robots else None
        self.v = Mlp(VIEW, 128, VISUAL, relu_out=True)
        self.g1 = Mlp(VIEW + 2, 128, GOAL, relu_out=True)
        self.memory = Cell(VISUAL + GOAL, HIDDEN)
        self.cells = nn.ModuleList(Cell(HIDDEN, HIDDEN) for _ in range(DELTA))
        self.fuses = nn.ModuleList(nn.Linear(HIDDEN, HIDDEN) for _ in range(DELTA))
        self.g2 = Mlp(GOAL_HIDDEN, 64, CELLS)
        self.classifier = Mlp(HIDDEN - GOAL_HIDDEN, 128, CLASSES)

    def observe(self, views, positions, memory):
        x = torch.cat([self.v(views), self.g1(torch.cat([views, positions], 1))], 1)
        gates = self.memory.input(x)
        if memory is None:  # a mission's first step: the zero memory, no recurrent product
            return Cell.update(gates, torch.zeros(x.shape[0], HIDDEN))
        m, w = memory
        return Cell.update(gates + self.memory.recurrent(m), w)

    def star(self, k, m, w, rows, distinct, slot):
        """H̄_k(mean_j H_k(m_j; m_i, w_i)) for the rows of degree k."""
        cell = self.cells[k - 1]
        proj = cell.input(m[distinct])[slot].view(rows.shape[0], k, 4 * HIDDEN)
        gates = proj + cell.recurrent(m[rows]).unsqueeze(1)
        h, _ = Cell.update(gates, w[rows].unsqueeze(1))
        return self.fuses[k - 1](h.mean(1))

    def fuse(self, m, w, groups, star=None):
        star = star or self.star
        delta = torch.zeros_like(m)
        for k, rows, distinct, slot in groups:
            delta = delta.index_add(0, rows, star(k, m, w, rows, distinct, slot))
        return m + delta

    def class_logits(self, m_hat):
        return self.classifier(m_hat[:, : HIDDEN - GOAL_HIDDEN])

    def goal_logits(self, m_hat):
        return self.g2(m_hat[:, HIDDEN - GOAL_HIDDEN :])


def star_groups(maps, robots, gen):
    """Degree groups of one step: robots at random positions, each hearing the others within
    range, the δ nearest if more; as index tensors (rows, distinct neighbours, slots)."""
    pos = torch.rand(maps, robots, 2, generator=gen) * MAP
    dist = torch.cdist(pos, pos)
    dist.diagonal(dim1=1, dim2=2).fill_(float("inf"))
    order = dist.argsort(-1)[..., :DELTA]
    near = dist.gather(-1, order) <= RANGE
    degree = near.sum(-1).flatten()
    base = (torch.arange(maps) * robots).view(maps, 1, 1)
    neighbours = (order + base).view(maps * robots, order.shape[-1])
    groups = []
    for k in range(1, DELTA + 1):
        rows = (degree == k).nonzero().flatten()
        if len(rows) == 0:
            continue
        heard = neighbours[rows, :k].flatten()
        distinct, slot = heard.unique(return_inverse=True)
        groups.append((k, rows, distinct, slot))
    return groups


def inputs(rows, gen):
    return torch.rand(rows, VIEW, generator=gen), torch.rand(rows, 2, generator=gen) * 2 - 1


class Net:
    """The brain's step functions, eager or each `torch.compile`d (dynamic shapes)."""

    def __init__(self, brain, compiled):
        self.compiled = compiled
        # The star step specialises on its degree k (1..δ) and the warm-ups meet every shape
        # class; dynamo's default of 8 compilations a function fell back to eager in timing.
        torch._dynamo.config.recompile_limit = 64
        wrap = (lambda f: torch.compile(f, dynamic=True)) if compiled else (lambda f: f)
        self.brain = brain
        self.observe = wrap(brain.observe)
        self.star = wrap(brain.star)
        self.class_logits = wrap(brain.class_logits)
        self.goal_logits = wrap(brain.goal_logits)
        self.complete = wrap(brain.complete) if brain.complete else None

    def fuse(self, m, w, groups):
        return self.brain.fuse(m, w, groups, self.star)

    def hear(self, maps, robots, gen):
        """What one step's fusion hears: Complete's slots, or star degree groups."""
        return complete_others(maps, robots) if self.complete else star_groups(maps, robots, gen)

    def fuse_heard(self, m, w, heard):
        return self.complete(m, w, heard) if self.complete else self.fuse(m, w, heard)


def mission(net, maps, robots, horizon, gen):
    """One batch of missions, inference: goals by argmax each step but the last, beliefs at the end."""
    memory = None
    for t in range(horizon):
        views, positions = inputs(maps * robots, gen)
        m, w = net.observe(views, positions, memory)
        m_hat = net.fuse(m, w, star_groups(maps, robots, gen))
        if t + 1 < horizon:
            net.goal_logits(m_hat).argmax(1)
        memory = (m_hat, w)
    return net.class_logits(m_hat).softmax(1)


def eval_rate(net, robots, rows_per_batch, seconds, gen):
    maps = max(1, rows_per_batch // robots)
    with torch.inference_mode():
        for _ in range(3):  # warm-up (and compilation)
            mission(net, maps, robots, 12, gen)
        done, started = 0, time.perf_counter()
        while time.perf_counter() - started < seconds:
            mission(net, maps, robots, 12, gen)
            done += maps * robots * 12
        return done / (time.perf_counter() - started)


def mission_ms(net, runs, gen):
    """One 80-robot, 15-step mission at a time (the bench's latency figure, without its JSON), median ms."""
    times = []
    with torch.inference_mode():
        for i in range(runs + 3):  # the first three warm up (and compile)
            started = time.perf_counter()
            mission(net, 1, 80, 15, gen)
            if i >= 3:
                times.append((time.perf_counter() - started) * 1000)
    return sorted(times)[len(times) // 2]


def train_step(net, optim, maps, robots, horizon, gen):
    """The bench's training step (N robots on `maps` maps, T = 12): beliefs every step, goals
    sampled, loss = CE (mean over steps and the final, weighted) + REINFORCE − entropy bonus, Adam."""
    labels = torch.randint(0, CLASSES, (maps * robots,), generator=gen)
    memory, ces, logps, ents = None, [], [], []
    for t in range(horizon):
        views, positions = inputs(maps * robots, gen)
        m, w = net.observe(views, positions, memory)
        m_hat = net.fuse_heard(m, w, net.hear(maps, robots, gen))
        ces.append(F.cross_entropy(net.class_logits(m_hat), labels, reduction="none"))
        if t + 1 < horizon:
            logp = F.log_softmax(net.goal_logits(m_hat), 1)
            chosen = torch.multinomial(logp.detach().exp(), 1, generator=gen)
            logps.append(logp.gather(1, chosen).squeeze(1))
            ents.append(-(logp.exp() * logp).sum(1))
        memory = (m_hat, w)
    reward = -ces[-1].detach().view(maps, robots).mean(1)
    adv = ((reward - reward.mean()) / (reward.std(unbiased=False) + 1e-3)).repeat_interleave(robots)
    cls = torch.stack(ces).mean() * 0.5 + ces[-1].mean() * 0.5
    loss = cls - (torch.stack(logps).sum(0) * adv).mean() / horizon * 1.0 - torch.stack(ents).mean() * 0.01
    optim.zero_grad(set_to_none=True)
    loss.backward()
    optim.step()


def train_rate(net, steps, gen, maps=64, robots=5):
    """Training steps per second of `maps` maps of `robots` robots."""
    optim = torch.optim.Adam(net.brain.parameters(), lr=3e-3)
    for _ in range(3):  # warm-up (and compilation)
        train_step(net, optim, maps, robots, 12, gen)
    started = time.perf_counter()
    for _ in range(steps):
        train_step(net, optim, maps, robots, 12, gen)
    return steps / (time.perf_counter() - started)


def train_scale(compiled, steps, gen):
    """`mapswarm bench`'s train-scale: robot-steps per second of a training step at N = 5, 20
    and 80, star and Complete-⟨N⟩ (a fresh network of N − 1 slots), 320 / N maps a step."""
    rates = {"star": {}, "complete": {}}
    for fusion in rates:
        for robots in (5, 20, 80):
            net = Net(Brain(robots if fusion == "complete" else None), compiled)
            maps = max(1, 320 // robots)
            rate = train_rate(net, steps, gen, maps, robots) * maps * robots * 12
            rates[fusion][str(robots)] = rate
            print(f"training {fusion} N={robots} ({maps} maps): {rate:.0f} robot-steps/s")
    return rates


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=5.0, help="timed seconds per evaluation figure")
    ap.add_argument("--train-steps", type=int, default=10)
    ap.add_argument("--compile", action="store_true", help="torch.compile the step functions (dynamic shapes)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="torch-reference.json")
    ap.add_argument("--only-train-scale", action="store_true", help="time only the training step at N = 5, 20, 80")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    gen = torch.Generator().manual_seed(a.seed)
    net = Net(Brain(), a.compile)
    report = {
        "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(),
        "threads": a.threads,
        "compiled": a.compile,
        "seed": a.seed,
        "eval_robot_steps_per_s": {},
    }
    if not a.only_train_scale:
        for robots, rows in [(1, 512), (10, 510), (80, 480)]:
            rate = eval_rate(net, robots, rows, a.seconds, gen)
            report["eval_robot_steps_per_s"][str(robots)] = rate
            print(f"eval N={robots}: {rate:.0f} robot-steps/s")
        report["mission_n80_t15_ms"] = mission_ms(net, 20, gen)
        print(f"mission N=80 T=15 (median of 20): {report['mission_n80_t15_ms']:.1f} ms")
        report["train_steps_per_s"] = train_rate(net, a.train_steps, gen)
        print(f"training (N=5, B=64, T=12): {report['train_steps_per_s']:.2f} steps/s")
    report["train_robot_steps_per_s"] = train_scale(a.compile, 3, gen)
    with open(a.out, "w") as f:
        json.dump(report, f, indent=2)
        f.write("\n")


if __name__ == "__main__":
    main()
