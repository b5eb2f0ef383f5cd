"""The image teacher of cross-modal learning: CLIP image embeddings of each corpus sample's rendered views.

SUGAR's teacher is OpenCLIP ViT-bigG-14. No package registry ships CLIP weights, so the teacher is a directory a
user supplies in the Hugging Face ``transformers`` format (``config.json`` + weights of a
``CLIPVisionModelWithProjection`` or a full ``CLIPModel``; OpenCLIP's LAION models are published in that format
beside their OpenCLIP files). ``transformers`` runs it without torchvision, which does not install beside this
package's CPU torch.

``sugar-bc image-teacher`` renders every sample's views (``sugar_envs.scenes.views``) and stores, per sub-corpus,
``image_teacher/<teacher id>/features.npy``: (S, F) float16, the mean of a sample's view embeddings, normalised and
scaled by sqrt(F) as the text teacher's are. It works in parts of ``PART_SIZE`` samples, each written atomically,
so an interrupted run resumes. ``sugar-bc pretrain --image-teacher DIR`` reads them.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sugar_envs.files import write_json_atomic

FEATURES_DIR = "image_teacher"
FEATURES_FILE = "features.npy"
INFO_FILE = "info.json"
PART_SIZE = 256
WEIGHT_SUFFIXES = (".safetensors", ".bin")


class ImageTeacherError(ValueError):
    """A missing or unusable image teacher or feature file."""


@dataclass(frozen=True)
class ImageTeacherConfig:
    """``sugar-bc image-teacher``: CLIP image features of every sample's rendered views, for ``pretrain
    --image-teacher``."""

    data: str
    """A sub-corpus (a folder with ``corpus.json``), or a corpus folder: then every sub-corpus in it."""
    clip: str
    """CLIP directory in the transformers format (``config.json`` + weights), which you supply."""
    image_size: int = 224
    """Side of the rendered views in pixels (resized to the model's input size)."""
    device: str = "cpu"
    """``cpu`` or ``cuda``."""

    def __post_init__(self) -> None:
        if isinstance(self.image_size, bool) or not isinstance(self.image_size, int) or self.image_size < 8:
            raise ValueError(f"image_size must be an int >= 8, got {self.image_size!r}")
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device must be cpu or cuda, got {self.device!r}")


def sub_corpora(data: str | Path) -> list[Path]:
    """The sub-corpus ``data``, or every sub-corpus folder directly inside it."""
    data = Path(data)
    if (data / "corpus.json").exists():
        return [data]
    found = sorted(p for p in data.iterdir() if (p / "corpus.json").exists()) if data.is_dir() else []
    if not found:
        raise ImageTeacherError(f"{data}: neither a corpus (no corpus.json) nor a folder of corpora")
    return found


def weight_files(directory: Path) -> list[Path]:
    return sorted(p for p in directory.iterdir() if p.suffix in WEIGHT_SUFFIXES)


def teacher_id(directory: str | Path) -> str:
    """A short id of a teacher directory: a hash of its ``config.json`` and its weight files' names and sizes
    (hashing gigabytes of weights at every run would cost minutes)."""
    directory = Path(directory)
    config = directory / "config.json"
    if not config.is_file():
        raise ImageTeacherError(f"{directory}: no config.json (the image teacher is a transformers CLIP directory "
                                "you supply; none can be downloaded here)")
    weights = weight_files(directory)
    if not weights:
        raise ImageTeacherError(f"{directory}: no weight file ({' or '.join(WEIGHT_SUFFIXES)})")
    digest = hashlib.sha256(config.read_bytes())
    for path in weights:
        digest.update(f"{path.name}:{path.stat().st_size}".encode())
    return digest.hexdigest()[:12]


def load_vision_tower(directory: Path):
    """A ``CLIPVisionModelWithProjection`` from a directory holding one, or the vision half of a full ``CLIPModel``
    (which does not load into the vision class directly)."""
    from transformers import CLIPModel, CLIPVisionModelWithProjection

    if json.loads((directory / "config.json").read_text()).get("model_type") != "clip":
        return CLIPVisionModelWithProjection.from_pretrained(str(directory), local_files_only=True)
    full = CLIPModel.from_pretrained(str(directory), local_files_only=True)
    config = full.config.vision_config
    config.projection_dim = full.config.projection_dim
    tower = CLIPVisionModelWithProjection(config)
    tower.vision_model.load_state_dict(full.vision_model.state_dict())
    tower.visual_projection.load_state_dict(full.visual_projection.state_dict())
    return tower


class CLIPImageEncoder:
    """A frozen CLIP vision tower with its projection: ``embed`` maps pictures to normalised embeddings."""

    def __init__(self, directory: str | Path, device: str = "cpu"):
        self.directory, self.id = Path(directory), teacher_id(directory)
        try:
            self.model = load_vision_tower(self.directory)
        except (OSError, ValueError, RuntimeError) as error:
            raise ImageTeacherError(f"{directory}: not a loadable CLIP vision model ({error})") from None
        self.model.eval().to(device)
        self.device = device
        vision = self.model.config
        self.image_size = int(vision.image_size)
        self.feature_dim = int(vision.projection_dim)
        preprocessor = self.directory / "preprocessor_config.json"
        settings = json.loads(preprocessor.read_text()) if preprocessor.exists() else {}
        # CLIP's normalisation (OpenAI's statistics, which OpenCLIP's LAION models keep) unless the directory says
        self.mean = torch.tensor(settings.get("image_mean", (0.48145466, 0.4578275, 0.40821073))).view(1, 3, 1, 1)
        self.std = torch.tensor(settings.get("image_std", (0.26862954, 0.26130258, 0.27577711))).view(1, 3, 1, 1)

    def embed(self, pictures: np.ndarray) -> torch.Tensor:
        """(V, H, W, 3) uint8 square pictures -> (V, F) unit-norm embeddings. Pictures are resized (bicubic) to the
        model's input size; the views are square, so nothing is cropped."""
        if pictures.ndim != 4 or pictures.shape[-1] != 3 or pictures.dtype != np.uint8:
            raise ValueError(f"pictures must be (V, H, W, 3) uint8, got {pictures.shape} {pictures.dtype}")
        x = torch.from_numpy(np.ascontiguousarray(pictures)).permute(0, 3, 1, 2).float() / 255.0
        x = torch.nn.functional.interpolate(x, size=(self.image_size, self.image_size), mode="bicubic",
                                            align_corners=False).clamp(0, 1)
        x = ((x - self.mean) / self.std).to(self.device)
        with torch.no_grad():
            embeds = self.model(pixel_values=x).image_embeds
        return torch.nn.functional.normalize(embeds.float(), dim=-1).cpu()


def features_dir(corpus: str | Path, teacher: str) -> Path:
    return Path(corpus) / FEATURES_DIR / teacher


def compute_image_features(corpus: str | Path, encoder: CLIPImageEncoder, count: int,
                           views: Callable[[int], Iterator[tuple[int, np.ndarray]]], image_size: int,
                           progress: bool = True) -> Path:
    """Embed the views of every sample of one sub-corpus of ``count`` samples; ``views(start)`` yields (index,
    (C, H, W, 3) pictures) from sample ``start`` on. Finished parts are kept, so a re-run resumes. Returns the
    features file."""
    from tqdm import tqdm

    out = features_dir(corpus, encoder.id)
    final = out / FEATURES_FILE
    info = {"teacher": str(encoder.directory), "teacher_id": encoder.id, "feature_dim": encoder.feature_dim,
            "image_size": image_size, "count": count}
    if final.exists():
        check_info(out, info)
        return final
    parts = out / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    if (out / INFO_FILE).exists():
        check_info(out, info)
    else:
        write_json_atomic(out / INFO_FILE, info)
    part_count = -(-count // PART_SIZE)
    done = {p for p in range(part_count) if (parts / f"part_{p:05d}.npy").exists()}
    scale = math.sqrt(encoder.feature_dim)
    bar = tqdm(total=count, initial=min(count, len(done) * PART_SIZE), desc=f"image teacher {Path(corpus).name}",
               unit="sample", disable=not progress)
    missing = [p for p in range(part_count) if p not in done]
    rows: list[np.ndarray] = []
    if missing:
        expected = missing[0] * PART_SIZE
        for index, pictures in views(expected):  # parts are written in order: holes are rare, rendered anyway
            if index != expected:
                raise ImageTeacherError(f"{corpus}: views came out of order (sample {index}, expected {expected})")
            expected += 1
            part = index // PART_SIZE
            if part in done:
                continue
            mean = encoder.embed(pictures).mean(0)
            rows.append((scale * torch.nn.functional.normalize(mean, dim=0)).numpy())
            bar.update(1)
            if index + 1 == min(count, (part + 1) * PART_SIZE):
                save_atomic(parts / f"part_{part:05d}.npy", np.stack(rows).astype(np.float16))
                done.add(part)
                rows = []
            if len(done) == part_count:
                break
        if len(done) != part_count:
            raise ImageTeacherError(f"{corpus}: {expected} samples rendered, the corpus holds {count}")
    bar.close()
    features = np.concatenate([np.load(parts / f"part_{p:05d}.npy") for p in range(part_count)])
    save_atomic(final, features)
    for p in range(part_count):
        (parts / f"part_{p:05d}.npy").unlink()
    parts.rmdir()
    return final


def save_atomic(path: Path, array: np.ndarray) -> None:
    tmp = path.with_name(f".{path.name}.tmp.npy")
    np.save(tmp, array)
    tmp.replace(path)


def check_info(out: Path, expected: dict) -> None:
    saved = json.loads((out / INFO_FILE).read_text())
    differing = sorted(k for k in ("feature_dim", "image_size", "count") if saved.get(k) != expected[k])
    if differing:
        raise ImageTeacherError(f"{out} holds features made with other settings ({', '.join(differing)}: "
                                f"{[saved.get(k) for k in differing]} against {[expected[k] for k in differing]}); "
                                "delete it to recompute")


def image_feature_dim(corpus: str | Path, teacher: str | Path) -> int:
    """Feature size of the stored image-teacher features of one sub-corpus (from its info file)."""
    path = features_dir(corpus, teacher_id(teacher)) / INFO_FILE
    if not path.exists() or not (path.parent / FEATURES_FILE).exists():
        raise ImageTeacherError(f"{corpus}: no image-teacher features for {teacher}; run `sugar-bc image-teacher "
                                f"--data {Path(corpus).parent} --clip {teacher}` first")
    return int(json.loads(path.read_text())["feature_dim"])


def load_image_features(corpus: str | Path, teacher: str | Path, count: int) -> np.ndarray:
    """(count, F) float32 features of one sub-corpus for the teacher directory ``teacher``."""
    path = features_dir(corpus, teacher_id(teacher)) / FEATURES_FILE
    if not path.exists():
        raise ImageTeacherError(f"{corpus}: no image-teacher features for {teacher}; run `sugar-bc image-teacher "
                                f"--data {Path(corpus).parent} --clip {teacher}` first")
    features = np.load(path).astype(np.float32)
    if len(features) != count:
        raise ImageTeacherError(f"{path}: {len(features)} rows for a corpus of {count} samples")
    return features
