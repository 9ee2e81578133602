"""``ma2cl probe ENCODER... --data DIR``: linear probes of frozen encoders against the dataset's labels.

    ma2cl probe runs/ma2cl runs/major --data data/flock --baseline random --baseline raw --out reports/flock

For every step and agent of the dataset, each encoder's frozen feature of that agent (``[E]``; for
the MAT encoder it already mixes teammates) is regressed linearly onto targets from the labels:

- category ``own``: per-agent labels (``TeamSpec.label_agent_axis`` declares their agent axis), e.g.
  drones' ``position``, ``velocity``, ``attitude``, ``angular_velocity`` [N, 3], mamujoco's
  ``joint_pos``/``joint_vel``; the target of agent i is its slice along the agent axis;
- category ``teammates``: per-agent labels named ``teammates*``, e.g. ``teammates_rel_position``
  [N, N-1, 3] (the others relative to agent i); agent i's slice again;
- category ``global``: team-level labels (agent axis None, e.g. mamujoco's ``root_pos``,
  ``root_vel`` [3] on every layout), and the dataset's ``global_state`` [S]; the same target for
  every agent of the step.

Every component is one target (``position/0`` .. ``position/2``). Episodes are split 70/10/20 by the
dataset's own split; features are standardised with train statistics; one ridge regression per
target with the regularisation picked on val from a grid (closed form for all targets and all
values at once, from one eigendecomposition of the train covariance); R^2 and MSE on test. Targets
whose train standard deviation is below ``--min-std`` are skipped and listed as such.
Baselines: ``random`` = the same architecture as the first encoder at random init, and ``random-<kind>`` (e.g.
``random-mat``) for each other architecture among the encoders, so that every encoder has its own random-init
reference; ``raw`` = the agent's observation itself (images: 4x4 average-pooled, flattened).

Two probes isolate teammate information (docs/probe.md, "Teammate information"):

- ``teammates_beyond_own`` (a derived category, not part of ``mean``): per teammate target, the
  R^2 of a ridge probe on [the agent's own raw observation (as the raw baseline featurizes it), the
  features] minus the R^2 on the own raw observation alone (``teammates_own_only``), same split and
  alpha selection: what the features add about the teammates beyond what the agent's own state implies;
- ``held_out_agent`` (team encoders, kind ``mat``, only): agent j's ``own`` targets from the mean
  feature row of the other agents, computed with agent j's observation zeroed (so attention cannot
  carry it into their rows): what the team's features say about an agent they do not see.

Report (``--out REPORT``): ``REPORT/probe.json`` =
``{"encoders": {name: {"targets": {t: {"r2", "mse", "alpha", ["r2_beyond_own"], ["r2_held_out"]}},
"categories": {cat: r2, "teammates_beyond_own": gain}, "mean": r2, ["held_out_agent": r2]}},
"teammates_own_only": {t: r2}, "skipped": [...], ...}``, ``REPORT/probe.md`` (a Markdown table) and ``REPORT/probe.png``
(bars per category and encoder). ``mean`` is the mean over categories of the per-category mean R^2.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import tyro

from ma2cl.core.config import save_json
from ma2cl.core.errors import UserError
from ma2cl.core.jsonio import write_json

CATEGORIES = ("own", "teammates", "global")
BEYOND_OWN = "teammates_beyond_own"
"""Derived category: what the features add about teammate targets beyond the agent's own raw observation."""
HELD_OUT = "held_out_agent"
"""Team encoders only: agent j's own targets from the other agents' feature rows."""
OWN_RAW_KEY = "raw/own"
"""Featurizer key of the own raw observation (a '/' cannot be in an encoder's directory name)."""
DEFAULT_ALPHAS = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0)


@dataclass
class ProbeConfig:
    """Linear-probe frozen encoders against the dataset's labels."""

    encoders: tyro.conf.Positional[tuple[Path, ...]] = ()
    """Pretraining run directories (or checkpoint directories) whose encoders to probe."""
    data: Path = Path("data")
    """Dataset directory with labels (its train/val/test split is used)."""
    baseline: tyro.conf.UseAppendAction[tuple[Literal["random", "raw"], ...]] = ()
    """Baselines to add (repeatable): random = each encoder's architecture at random init (random, random-<kind>
    for other architectures); raw = the observation itself."""
    out: Path | None = None
    """Report directory (probe.json, probe.md, probe.png); none = print only."""
    json: bool = False
    """Print the JSON report to stdout (otherwise the Markdown table)."""
    alphas: tuple[float, ...] = DEFAULT_ALPHAS
    """Ridge regularisation grid (on the standardised-feature covariance scale); chosen per target on val."""
    min_std: float = 1e-6
    """Skip targets whose train standard deviation is below this."""
    max_steps: int = 0
    """Use at most this many steps per split (evenly spaced episodes are kept whole; 0 = all)."""
    batch: int = 2048
    """Steps per feature-extraction batch."""
    seed: int = 0
    """Seed of the random-init baselines (each is built right after seeding with it)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where encoders run: auto = cuda when available."""


# ----------------------------------------------------------------------------- targets


@dataclass
class TargetSet:
    """Which label components are targets, and in which category."""

    names: list[str]
    categories: list[str]
    fields: list[tuple[str, str, int, int | None]]
    """Per label field: (field, category, number of components per agent row, declared agent axis)."""


def label_category(name: str, agent_axis: int | None) -> str:
    """By the label's declared agent axis (``TeamSpec.label_agent_axis``), never by its shape:
    teammates: a per-agent label whose name starts with 'teammates'; own: any other per-agent label;
    global: a team-level label (agent axis None)."""
    if agent_axis is None:
        return "global"
    return "teammates" if name.startswith("teammates") else "own"


def target_set(spec) -> TargetSet:
    """The targets of ``spec``'s labels and global state (see the module docstring)."""
    names, cats, fields = [], [], []
    items = [(f"labels/{k}", k, tuple(v), spec.agent_axis(k)) for k, v in spec.labels.items()]
    items.append(("global_state", "global_state", (spec.global_state_size,), None))
    for field, name, shape, axis in items:
        cat = "global" if field == "global_state" else label_category(name, axis)
        per_row = shape if axis is None else shape[:axis] + shape[axis + 1 :]
        size = int(np.prod(per_row)) if len(per_row) else 1
        if size == 0:
            continue
        fields.append((field, cat, size, axis))
        names += [f"{name}/{j}" for j in range(size)]
        cats += [cat] * size
    return TargetSet(names, cats, fields)


def rows_of_targets(ds, episodes: np.ndarray, targets: TargetSet) -> np.ndarray:
    """Targets of those episodes: [T * N, n_targets] float64 (row = step t, agent i, agent fastest)."""
    n = ds.spec.n_agents
    parts = []
    for field, _cat, size, axis in targets.fields:
        a = ds.read(field, episodes).astype(np.float64)
        t = a.shape[0]
        if axis is None:
            a = np.repeat(a.reshape(t, 1, size), n, axis=1)
        else:
            a = np.moveaxis(a, 1 + axis, 1)  # [T, N, rest...]: row i is agent i
        parts.append(a.reshape(t * n, size))
    return np.concatenate(parts, axis=1)


# ----------------------------------------------------------------------------- features


class RawFeatures:
    """The observation itself: [B, N, D] -> [B, N, D]; images [B, N, H, W, C] -> 4x4 average-pooled, flattened."""

    def __init__(self, spec):
        self.image = spec.obs_kind == "image"

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        if not self.image:
            return obs.float()
        b, n, h, w, c = obs.shape
        x = obs.reshape(b * n, h, w, c).permute(0, 3, 1, 2).float() / 255.0
        x = torch.nn.functional.avg_pool2d(x, 4, ceil_mode=True)
        return x.reshape(b, n, -1)


def extract(featurizers: dict, ds, episodes: np.ndarray, batch: int, device) -> dict[str, np.ndarray]:
    """Features of every step and agent of ``episodes``: name -> [T * N, F] float32 (agent fastest)."""
    out: dict[str, list[np.ndarray]] = {name: [] for name in featurizers}
    lengths = ds.episode_length[episodes]
    groups, cur, acc = [], [], 0
    for e, length in zip(episodes, lengths):  # episodes grouped into about `batch` steps
        cur.append(e)
        acc += int(length)
        if acc >= batch:
            groups.append(cur)
            cur, acc = [], 0
    if cur:
        groups.append(cur)
    with torch.no_grad():
        for g in groups:
            obs = torch.from_numpy(ds.read("obs", np.asarray(g, np.int64)))
            for name, f in featurizers.items():
                parts = [f(obs[i : i + batch].to(device)) for i in range(0, len(obs), batch)]
                z = torch.cat(parts).float().cpu().numpy()
                out[name].append(z.reshape(-1, z.shape[-1]))
    return {name: np.concatenate(v) for name, v in out.items()}


# ----------------------------------------------------------------------------- ridge


def ridge_probe(
    x_train: np.ndarray,
    y_train: np.ndarray,
    x_val: np.ndarray,
    y_val: np.ndarray,
    x_test: np.ndarray,
    y_test: np.ndarray,
    alphas=DEFAULT_ALPHAS,
) -> dict[str, np.ndarray]:
    """Ridge regression of every target column at once, regularisation chosen per target on val.

    x_*: [M, F] features, y_*: [M, T] targets. Features are standardised and targets centred with
    train statistics; for each alpha, W = (C + alpha I)^-1 X^T y / M with C = X^T X / M, computed
    for all alphas and targets from one eigendecomposition of C. Returns r2 [T], mse [T] (test),
    alpha [T] (chosen), val_mse [T].
    """
    x_train, x_val, x_test = (np.asarray(a, np.float64) for a in (x_train, x_val, x_test))
    y_train, y_val, y_test = (np.asarray(a, np.float64) for a in (y_train, y_val, y_test))
    mu, sd = x_train.mean(0), x_train.std(0)
    sd = np.where(sd > 1e-12, sd, 1.0)
    xs = [(a - mu) / sd for a in (x_train, x_val, x_test)]
    ymu = y_train.mean(0)
    m = xs[0].shape[0]
    cov = xs[0].T @ xs[0] / m  # [F, F]
    evals, evecs = np.linalg.eigh(cov)
    evals = np.clip(evals, 0.0, None)
    proj = evecs.T @ (xs[0].T @ (y_train - ymu) / m)  # [F, T]
    val_v = xs[1] @ evecs  # [Mv, F]
    alphas = np.asarray(alphas, np.float64)
    best_mse: np.ndarray = np.full(y_train.shape[1], np.inf)
    best_alpha: np.ndarray = np.zeros(y_train.shape[1])
    for a in alphas:
        coef_v = proj / (evals + a)[:, None]  # weights in the eigenbasis [F, T]
        mse = ((val_v @ coef_v + ymu - y_val) ** 2).mean(0)
        better = mse < best_mse
        best_mse = np.where(better, mse, best_mse)
        best_alpha = np.where(better, a, best_alpha)
    coef = evecs @ (proj / (evals[:, None] + best_alpha[None, :]))  # [F, T], alpha per target
    pred = xs[2] @ coef + ymu
    mse = ((pred - y_test) ** 2).mean(0)
    var = y_test.var(0)
    r2 = 1.0 - mse / np.where(var > 0, var, np.nan)
    return {"r2": r2, "mse": mse, "alpha": best_alpha, "val_mse": best_mse}


# ----------------------------------------------------------------------------- the job


def _subsample(ds, episodes: np.ndarray, max_steps: int) -> np.ndarray:
    if max_steps <= 0 or ds.episode_length[episodes].sum() <= max_steps:
        return episodes
    mean_len = float(ds.episode_length[episodes].mean())
    keep = max(1, int(max_steps / mean_len))
    return episodes[np.linspace(0, len(episodes) - 1, keep).round().astype(int)]


def _names(paths: tuple[Path, ...]) -> list[str]:
    names = []
    for p in paths:
        base = Path(p).resolve().name
        if base.isdigit() or base == "last":
            base = Path(p).resolve().parent.parent.name
        name, i = base, 2
        while name in names or name in ("random", "raw") or name.startswith("random-"):
            name, i = f"{base}-{i}", i + 1
        names.append(name)
    return names


def _check_config(cfg: ProbeConfig) -> torch.device:
    """Validate the options; the device to run the encoders on."""
    if not cfg.encoders and not cfg.baseline:
        raise UserError("probe: give at least one encoder run directory or a --baseline (random, raw)")
    if "random" in cfg.baseline and not cfg.encoders:
        raise UserError("--baseline random needs an encoder run: it is that architecture at random init")
    if not cfg.alphas or min(cfg.alphas) <= 0:
        raise UserError(f"--alphas {cfg.alphas}: expected positive values")
    from ma2cl.core.device import device_kind

    return torch.device(device_kind(cfg.device))


def random_baselines(descriptions: list[dict]) -> dict[str, dict]:
    """The random-init baselines of the encoders with these descriptions: name -> architecture, one per distinct
    architecture in order, ``random`` for the first and ``random-<kind>`` (``-2``, ... if taken) for each other."""
    out: dict[str, dict] = {}
    for d in descriptions:
        if any(d["config"] == seen["config"] for seen in out.values()):
            continue
        name, i = ("random" if not out else f"random-{d['config']['kind']}"), 2
        while name in out:
            name, i = f"random-{d['config']['kind']}-{i}", i + 1
        out[name] = d
    return out


def _featurizers(cfg: ProbeConfig, spec, device: torch.device) -> dict:
    """name -> feature extractor: the encoders of the runs, then the baselines."""
    from ma2cl.pretrain.encoders import check_encoder_fits, encoder_from_description, load_encoder

    featurizers: dict = {}
    for name, path in zip(_names(cfg.encoders), cfg.encoders):
        enc = load_encoder(path)
        check_encoder_fits(enc.describe(), spec, str(path))
        featurizers[name] = enc.to(device).eval()
    if "random" in cfg.baseline:
        for name, description in random_baselines([enc.describe() for enc in featurizers.values()]).items():
            torch.manual_seed(cfg.seed)
            featurizers[name] = encoder_from_description(description).to(device).eval()
    if "raw" in cfg.baseline:
        featurizers["raw"] = RawFeatures(spec)
    return featurizers


def _splits(cfg: ProbeConfig, ds) -> dict[str, np.ndarray]:
    """Episodes of the train/val/test splits (disjoint, none empty), subsampled to --max-steps."""
    splits = {s: _subsample(ds, ds.split(s), cfg.max_steps) for s in ("train", "val", "test")}
    for a, b in (("train", "val"), ("train", "test"), ("val", "test")):
        shared = np.intersect1d(splits[a], splits[b])
        if len(shared):
            raise RuntimeError(f"splits {a} and {b} share episodes {shared[:5].tolist()}")
    for s, eps in splits.items():
        if len(eps) == 0:
            raise UserError(
                f"{cfg.data}: the {s} split has no episodes (collect more episodes; the split is 70/10/20 by episode)"
            )
    return splits


def _encoder_result(res: dict, kept_names: list[str], kept_cats: list[str], n_features: int) -> dict:
    """One encoder's report entry from its ridge results: per target, per category, mean."""
    tgt = {
        n: {"r2": float(r), "mse": float(m), "alpha": float(a)}
        for n, r, m, a in zip(kept_names, res["r2"], res["mse"], res["alpha"])
    }
    cats = {}
    for c in CATEGORIES:
        vals = [tgt[n]["r2"] for n, cc in zip(kept_names, kept_cats) if cc == c and np.isfinite(tgt[n]["r2"])]
        if vals:
            cats[c] = float(np.mean(vals))
    return {"features": n_features, "targets": tgt, "categories": cats, "mean": float(np.mean(list(cats.values())))}


def _ridge(x: dict, y: dict, alphas) -> dict[str, np.ndarray]:
    """``ridge_probe`` on split dicts {train, val, test} of features and targets."""
    return ridge_probe(x["train"], y["train"], x["val"], y["val"], x["test"], y["test"], alphas)


def _add_beyond_own(entry: dict, own: dict, f: dict, y_tm: dict, tm_names: list[str], own_only, alphas) -> None:
    """Per teammate target ``r2_beyond_own`` = R^2 on [own raw observation, features] minus R^2 on the own raw
    observation alone (``own_only``, the same split and alpha selection); their mean under
    ``categories[BEYOND_OWN]``."""
    both = _ridge({s: np.concatenate([own[s], f[s]], axis=1) for s in f}, y_tm, alphas)
    vals = []
    for name, r_both, r_own in zip(tm_names, both["r2"], own_only["r2"]):
        gain = float(r_both - r_own)
        entry["targets"][name]["r2_beyond_own"] = gain
        if np.isfinite(gain):
            vals.append(gain)
    if vals:
        entry["categories"][BEYOND_OWN] = float(np.mean(vals))


def is_team_encoder(featurizer) -> bool:
    """Whether the featurizer is a team encoder (kind ``mat``: an agent's feature already mixes its teammates)."""
    return getattr(getattr(featurizer, "cfg", None), "kind", None) == "mat"


class HeldOutFeatures:
    """A team encoder with one agent held out: row j = mean of the other agents' features when agent j's
    observation is zeroed (so attention cannot carry it into their rows); [B, N, ...] -> [B, N, E]."""

    def __init__(self, encoder):
        self.encoder = encoder

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        n = obs.shape[1]
        rows = []
        for j in range(n):
            masked = obs.clone()
            masked[:, j] = 0
            z = self.encoder(masked).float()  # [B, N, E]
            rows.append((z.sum(1) - z[:, j]) / (n - 1))
        return torch.stack(rows, dim=1)


def _add_held_out(entry: dict, held: dict, y_own: dict, own_names: list[str], alphas) -> None:
    """Agent j's own targets from ``HeldOutFeatures`` (the other agents' rows, j's observation zeroed): per target
    ``r2_held_out``, their mean under ``held_out_agent``."""
    res = _ridge(held, y_own, alphas)
    vals = []
    for name, r in zip(own_names, res["r2"]):
        entry["targets"][name]["r2_held_out"] = float(r)
        if np.isfinite(r):
            vals.append(float(r))
    if vals:
        entry[HELD_OUT] = float(np.mean(vals))


def probe(cfg: ProbeConfig, extra: dict | None = None) -> dict:
    """Run the probes of ``cfg``; write the report and the resolved config if ``--out``; return the report dict.

    ``extra``: name -> featurizer (``obs [B, N, ...] -> [B, N, F]`` tensors) probed after the encoders and
    baselines, e.g. hand-made features in tests."""
    from ma2cl.datasets.reader import open_dataset

    device = _check_config(cfg)
    ds = open_dataset(cfg.data)
    spec = ds.spec
    featurizers = {**_featurizers(cfg, spec, device), **(extra or {})}
    splits = _splits(cfg, ds)
    targets = target_set(spec)
    ys = {s: rows_of_targets(ds, eps, targets) for s, eps in splits.items()}
    keep = ys["train"].std(0) >= cfg.min_std
    if not keep.any():
        raise UserError(f"{cfg.data}: every label target is (near) constant on the train split; nothing to probe")
    kept_names = [n for n, k in zip(targets.names, keep) if k]
    kept_cats = [c for c, k in zip(targets.categories, keep) if k]
    team = [n for n, f in featurizers.items() if spec.n_agents > 1 and is_team_encoder(f)]
    with_own = {**featurizers, OWN_RAW_KEY: RawFeatures(spec)}
    with_own.update({f"{n}/{HELD_OUT}": HeldOutFeatures(featurizers[n]) for n in team})
    feats = {s: extract(with_own, ds, eps, cfg.batch, device) for s, eps in splits.items()}
    own = {s: feats[s].pop(OWN_RAW_KEY) for s in feats}
    ys = {s: y[:, keep] for s, y in ys.items()}
    tm = [i for i, c in enumerate(kept_cats) if c == "teammates"]
    mine = [i for i, c in enumerate(kept_cats) if c == "own"]
    own_only = _ridge(own, {s: y[:, tm] for s, y in ys.items()}, cfg.alphas) if tm else None
    report: dict = {
        "data": str(cfg.data),
        "env_id": spec.env_id,
        "encoders": {},
        "skipped": [n for n, k in zip(targets.names, keep) if not k],
        "rows": {s: int(len(y)) for s, y in ys.items()},
        "episodes": {s: int(len(e)) for s, e in splits.items()},
    }
    if own_only is not None:
        report["teammates_own_only"] = {kept_names[i]: float(r) for i, r in zip(tm, own_only["r2"])}
    for name in featurizers:
        f = {s: feats[s][name] for s in feats}
        entry = _encoder_result(_ridge(f, ys, cfg.alphas), kept_names, kept_cats, int(f["train"].shape[1]))
        if own_only is not None:
            y_tm = {s: y[:, tm] for s, y in ys.items()}
            _add_beyond_own(entry, own, f, y_tm, [kept_names[i] for i in tm], own_only, cfg.alphas)
        if mine and name in team:
            held = {s: feats[s][f"{name}/{HELD_OUT}"] for s in feats}
            y_own = {s: y[:, mine] for s, y in ys.items()}
            _add_held_out(entry, held, y_own, [kept_names[i] for i in mine], cfg.alphas)
        report["encoders"][name] = entry
    if cfg.out is not None:
        write_report(report, Path(cfg.out))
        save_json(cfg, Path(cfg.out) / "config.json")  # the resolved job (--config OUT/config.json reruns it)
    print(json.dumps(report, indent=2) if cfg.json else markdown_table(report))
    if cfg.out is not None:  # on stderr with --json, so that stdout stays one JSON document
        where = f"probe: report in {Path(cfg.out) / 'probe.json'} (and probe.md, figure) in {cfg.out}"
        print(where, file=sys.stderr if cfg.json else sys.stdout, flush=True)
    return report


def _present(report: dict) -> list[str]:
    """The categories (then ``teammates_beyond_own``) that at least one encoder reports."""
    encs = report["encoders"].values()
    return [c for c in (*CATEGORIES, BEYOND_OWN) if any(c in e["categories"] for e in encs)]


def markdown_table(report: dict) -> str:
    """The report as a Markdown table: one row per encoder, test R^2 per category, mean, held-out agent."""
    cats = _present(report)
    held = any(HELD_OUT in e for e in report["encoders"].values())
    extra = [HELD_OUT] if held else []
    lines = [
        "| encoder | "
        + " | ".join(f"{c} R^2 gain" if c == BEYOND_OWN else f"{c} R^2" for c in cats)
        + " | mean |"
        + "".join(f" {c} R^2 |" for c in extra),
        "| --- |" + " --- |" * (len(cats) + 1 + len(extra)),
    ]
    for name, e in report["encoders"].items():
        cells = [f"{e['categories'][c]:.3f}" if c in e["categories"] else "-" for c in cats]
        tail = (f" {e[HELD_OUT]:.3f} |" if HELD_OUT in e else " - |") if held else ""
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {e['mean']:.3f} |" + tail)
    if report["skipped"]:
        lines.append("")
        lines.append(f"Skipped (near-constant on train): {', '.join(report['skipped'])}")
    return "\n".join(lines)


def write_report(report: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "probe.json", report)
    (out / "probe.md").write_text(
        f"Linear probes on {report['data']} ({report['env_id']}), test R^2\n\n" + markdown_table(report) + "\n"
    )
    names = list(report["encoders"])
    cats = _present(report) + ["mean"]
    fig, ax = plt.subplots(figsize=(1.5 + 1.2 * len(cats) * max(1, len(names)) / 3, 3.5))
    width = 0.8 / max(1, len(names))
    for i, name in enumerate(names):
        e = report["encoders"][name]
        vals = [e["mean"] if c == "mean" else e["categories"].get(c, np.nan) for c in cats]
        ax.bar(np.arange(len(cats)) + (i - (len(names) - 1) / 2) * width, vals, width, label=name)
    ax.set_xticks(np.arange(len(cats)), cats)
    ax.set_ylabel("test R^2")
    ax.set_ylim(min(0.0, ax.get_ylim()[0]), 1.0)
    ax.axhline(0, color="black", linewidth=0.5)
    ax.legend(fontsize=8)
    ax.set_title(f"Linear probes: {report['env_id']}")
    fig.tight_layout()
    fig.savefig(out / "probe.png", dpi=120)
    plt.close(fig)
