"""Training throughput (iterations/s, samples/s at batch 8) of the model presets and inference latency per
keystep. Prints a table and writes JSON.

    python benchmarks/train_throughput.py --out outputs/bench/train_throughput.json

Synthetic clouds (the cost does not depend on their content); grouping is timed separately because training
computes it in the data loader. Presets are measured round-robin in one process so ratios are meaningful.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np
import torch

from sugar_envs.files import write_json_atomic
from sugar_policy.model.batch import PolicyBatch
from sugar_policy.model.config import PRESETS
from sugar_policy.model.grouping import fpsample, group_cloud
from sugar_policy.model.policy import SugarPolicy, count_parameters, policy_loss

TEXT_TOKENS = 12


class RandomTextEncoder:
    """Stands in for the frozen text encoder: its cost is cached away in training (one encoding per string)."""

    def __init__(self, dim: int):
        self.feature_dim = dim

    def encode(self, texts: list[str], device) -> tuple[torch.Tensor, torch.Tensor]:
        return (torch.randn(len(texts), TEXT_TOKENS, self.feature_dim, device=device),
                torch.zeros(len(texts), TEXT_TOKENS, dtype=torch.bool, device=device))


def synthetic_batch(config, batch: int, seed: int) -> tuple[PolicyBatch, float]:
    """A batch of random clouds and the grouping's seconds per sample."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-1, 1, (batch, config.num_points, 3)).astype(np.float32)
    start = time.perf_counter()
    groups = [group_cloud(x, config.num_groups, config.group_size) for x in xyz]
    grouping_s = (time.perf_counter() - start) / batch
    return PolicyBatch(
        points=torch.from_numpy(np.concatenate([xyz, rng.uniform(-1, 1, xyz.shape).astype(np.float32)], -1)),
        prev_action=torch.randn(batch, 8), centre=torch.zeros(batch, 3), radius=torch.ones(batch),
        step=torch.zeros(batch, dtype=torch.long), instruction=["reach the red target"] * batch,
        centre_idx=torch.from_numpy(np.stack([g[0] for g in groups])),
        group_idx=torch.from_numpy(np.stack([g[1] for g in groups])),
        target=torch.randn(batch, 8)), grouping_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=5, help="timed rounds per preset (after one warm-up)")
    parser.add_argument("--presets", nargs="*", default=sorted(PRESETS))
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--out", default="outputs/bench/train_throughput.json")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    setups = {}
    for name in args.presets:
        config = PRESETS[name]
        model = SugarPolicy(config)
        model.attach_text_encoder(RandomTextEncoder(config.text_dim))
        optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4, fused=True)
        setups[name] = (config, model, optimizer, synthetic_batch(config, args.batch_size, 0),
                        synthetic_batch(config, 1, 1))
    train_s = {name: [] for name in setups}
    infer_s = {name: [] for name in setups}
    for round_ in range(args.rounds + 1):  # round 0 warms up
        for name, (_, model, optimizer, (batch, _), (single, single_grouping_s)) in setups.items():
            model.train()
            start = time.perf_counter()
            loss = policy_loss(model(batch), batch.target)
            optimizer.zero_grad()
            loss.total.backward()
            optimizer.step()
            took = time.perf_counter() - start
            model.eval()
            with torch.no_grad():
                start = time.perf_counter()
                model(single)
                inference = time.perf_counter() - start + single_grouping_s
            if round_:
                train_s[name].append(took)
                infer_s[name].append(inference)
    rows = []
    for name, (_, model, _, (_, grouping_s), _) in setups.items():
        step = statistics.median(train_s[name])
        rows.append({"preset": name, "parameters": count_parameters(model), "batch_size": args.batch_size,
                     "train_step_s": step, "iterations_per_s": 1 / step, "samples_per_s": args.batch_size / step,
                     "grouping_ms_per_sample": 1000 * grouping_s,
                     "inference_ms_per_keystep": 1000 * statistics.median(infer_s[name])})
    print(f"{'preset':<7} {'params':>8} {'step s':>7} {'it/s':>6} {'samples/s':>9} {'group ms':>8} {'infer ms':>8}")
    for r in rows:
        print(f"{r['preset']:<7} {r['parameters'] / 1e6:>7.2f}M {r['train_step_s']:>7.3f} "
              f"{r['iterations_per_s']:>6.2f} {r['samples_per_s']:>9.1f} {r['grouping_ms_per_sample']:>8.1f} "
              f"{r['inference_ms_per_keystep']:>8.1f}")
    meta = {"machine": platform.node(), "threads": torch.get_num_threads(), "fpsample": fpsample is not None,
            "torch": torch.__version__, "note": "medians; inference includes the sample's grouping"}
    print(f"wrote {write_json_atomic(args.out, {'meta': meta, 'rows': rows})}")


if __name__ == "__main__":
    main()
