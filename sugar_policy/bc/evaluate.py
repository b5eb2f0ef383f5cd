"""Closed-loop evaluation of a trained policy (``sugar-bc eval``), TASKS.md's protocol.

Episode i of a task uses seed ``seed + i`` (new scenes, not stored demos) and the task's keystep limit; the
env retries each keystep like SUGAR's evaluator. Writes ``<out>/<task_id>.json`` per task (success rate with a
95% Wilson interval, seeds, checkpoint, commit) and returns the rows of the printed table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sugar_policy.bc.dataset import prepare_cloud
from sugar_policy.bc.train import LAST_CHECKPOINT, TrainConfig, load_run_config, resolve_device
from sugar_policy.files import write_json_atomic
from sugar_policy.model.config import ModelConfig
from sugar_policy.model.policy import SugarPolicy
from sugar_policy.model.text import build_text_encoder


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass
class LoadedPolicy:
    model: SugarPolicy
    model_config: ModelConfig
    text_encoder: object
    env_options: dict
    checkpoint: Path
    step: int
    device: torch.device
    run_dir: Path
    train_config: TrainConfig

    @torch.no_grad()
    def act(self, obs: dict, rng: np.random.Generator) -> np.ndarray:
        """The next keystep (8,) for one keystep-env observation."""
        cloud = prepare_cloud(obs["pointcloud"][:, :3], obs["pointcloud"][:, 3:], self.model_config.num_points, rng,
                              (self.model_config.num_groups, self.model_config.group_size))
        text, padding = self.text_encoder.encode([obs["instruction"]], self.device)
        prev = np.concatenate([obs["gripper_pose"], obs["gripper_open"]]).astype(np.float32)
        batch = {k: v[None].to(self.device) for k, v in cloud.items()}
        step = torch.tensor([min(int(obs["keystep"][0]), self.model_config.max_steps - 1)], device=self.device)
        output = self.model(batch["points"], torch.from_numpy(prev)[None].to(self.device), batch["centre"],
                            batch["radius"], step, text, padding, batch["centre_idx"], batch["group_idx"])
        return output.action()[0].cpu().numpy()


def load_policy(checkpoint: str | Path, device: str = "auto") -> LoadedPolicy:
    """A run directory (its last checkpoint) or a checkpoint file inside one."""
    path = Path(checkpoint)
    ckpt = path / "checkpoints" / LAST_CHECKPOINT if path.is_dir() else path
    run_dir = path if path.is_dir() else ckpt.parent.parent
    if not ckpt.exists():
        raise FileNotFoundError(f"no checkpoint at {ckpt}")
    train_config, model_config, env_options = load_run_config(run_dir)
    torch_device = resolve_device(device)
    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    if ModelConfig.from_dict(state["model_config"]) != model_config:
        raise ValueError(f"{ckpt} was saved with another model config than {run_dir / 'config.json'}")
    model = SugarPolicy(model_config)
    model.load_state_dict(state["model"])
    text = build_text_encoder(train_config.text_backend, train_config.text_checkpoint, train_config.text_model_name,
                              train_config.text_feature_dim)
    return LoadedPolicy(model.to(torch_device).eval(), model_config, text, env_options, ckpt, state["step"],
                        torch_device, run_dir, train_config)


def evaluate_task(policy: LoadedPolicy, task_id: str, episodes: int, seed: int, variations: list[int],
                  record: int = 0, out: Path | None = None, commit: str = "unknown") -> dict:
    import gymnasium

    import sugar_envs  # noqa: F401

    env = gymnasium.make(task_id, observation=dict(policy.env_options["observation"]),
                         robot_mesh=policy.env_options["robot_mesh"],
                         render_mode="rgb_array" if record else None)
    results = []
    for i in range(episodes):
        episode_seed, variation = seed + i, variations[i % len(variations)]
        obs, info = env.reset(seed=episode_seed, options={"variation": variation})
        rng = np.random.default_rng([episode_seed, 7])
        frames = [env.render()] if i < record else []
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(policy.act(obs, rng))
            done = terminated or truncated
            if i < record:
                frames.append(env.render())
        results.append({"seed": episode_seed, "variation": variation, "success": bool(info["success"]),
                        "keysteps": int(obs["keystep"][0])})
        if i < record and out is not None:
            _save_strip(frames, out / f"{task_id}_seed{episode_seed}.png",
                        f"{task_id} seed {episode_seed}: {info['instruction']} -> "
                        f"{'success' if info['success'] else 'failure'}")
    env.close()
    successes = sum(r["success"] for r in results)
    low, high = wilson_interval(successes, episodes)
    report = {"task": task_id, "success_rate": successes / episodes, "ci95": [low, high], "successes": successes,
              "episodes": episodes, "seeds": [r["seed"] for r in results], "variations": variations,
              "results": results, "checkpoint": str(policy.checkpoint), "step": policy.step, "commit": commit}
    if out is not None:
        write_json_atomic(out / f"{task_id}.json", report)
    return report


def _save_strip(frames: list[np.ndarray], path: Path, title: str) -> None:
    """One row per keystep of the three camera images."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(frames), 1, figsize=(7.5, 2.6 * len(frames)), squeeze=False)
    for t, (ax, frame) in enumerate(zip(axes[:, 0], frames, strict=True)):
        ax.imshow(frame)
        ax.set_axis_off()
        ax.set_title("after reset" if t == 0 else f"after keystep {t}", fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def format_table(reports: list[dict]) -> str:
    lines = [f"{'task':<24} {'success':>8} {'95% CI':>15} {'episodes':>9}"]
    for r in reports:
        lines.append(f"{r['task']:<24} {100 * r['success_rate']:>7.1f}% "
                     f"[{100 * r['ci95'][0]:>5.1f}, {100 * r['ci95'][1]:>5.1f}] {r['episodes']:>9}")
    if len(reports) > 1:
        mean = np.mean([r["success_rate"] for r in reports])
        lines.append(f"{'mean':<24} {100 * mean:>7.1f}%")
    return "\n".join(lines)
