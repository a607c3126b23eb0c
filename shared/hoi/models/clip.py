"""The paper's CLIP-based scores, from a local CLIP model directory (transformers; never downloaded here).

CLIP score: 100 x max(0, cos(E_image(crop), E_text(prompt))), the crop being the tight box around the completed
target (its alpha), resized to the model's input. TC score: the mean cosine similarity of the image embeddings of
consecutive completed frames. `hoi bench amodal` adds both columns when HOI_CLIP_MODEL names such a directory.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

# OpenAI CLIP's preprocessing constants, used when the model directory has no preprocessor_config.json
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


class ClipScorer:
    def __init__(self, path: str | Path):
        try:
            import torch  # noqa: F401
            from transformers import CLIPModel, CLIPTokenizer
        except ImportError:
            raise ValueError("CLIP metrics need transformers: pip install 'hoi-amodal[clip]'") from None
        root = Path(path)
        if not (root / "config.json").is_file():
            raise ValueError(f"{root}: not a CLIP model directory (no config.json); weights are not downloaded")
        self.model = CLIPModel.from_pretrained(root).eval()
        self.tokenizer = CLIPTokenizer.from_pretrained(root)
        self.size = int(self.model.config.vision_config.image_size)
        pre = root / "preprocessor_config.json"
        cfg = json.loads(pre.read_text()) if pre.is_file() else {}
        self.mean = np.array(cfg.get("image_mean", CLIP_MEAN), np.float32)
        self.std = np.array(cfg.get("image_std", CLIP_STD), np.float32)
        self._text: dict[str, np.ndarray] = {}

    @staticmethod
    def _unit(v) -> np.ndarray:
        # transformers 5 returns the projected embedding as the output's pooler_output, earlier versions a tensor
        v = getattr(v, "pooler_output", v)
        v = v.detach().float().numpy()[0]
        return v / max(float(np.linalg.norm(v)), 1e-12)

    def image_embedding(self, rgba: np.ndarray) -> np.ndarray | None:
        """Unit embedding of the completed target (RGBA uint8) cropped to the tight box of its alpha."""
        import torch

        ys, xs = np.nonzero(rgba[..., 3] > 0)
        if len(xs) == 0:
            return None
        crop = rgba[ys.min():ys.max() + 1, xs.min():xs.max() + 1, :3]
        x = cv2.resize(crop, (self.size, self.size), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
        x = torch.from_numpy((x - self.mean) / self.std).permute(2, 0, 1)[None]
        with torch.no_grad():
            return self._unit(self.model.get_image_features(pixel_values=x))

    def text_embedding(self, prompt: str) -> np.ndarray:
        import torch

        if prompt not in self._text:
            ids = self.tokenizer([prompt], padding=True, return_tensors="pt")
            with torch.no_grad():
                self._text[prompt] = self._unit(self.model.get_text_features(**ids))
        return self._text[prompt]

    def scores(self, frames: list[np.ndarray], prompt: str) -> dict:
        """{'clip_score': mean over frames, 'tc_score': mean over consecutive pairs} of completed RGBA frames."""
        emb = [self.image_embedding(f) for f in frames]
        text = self.text_embedding(prompt)
        clip = [100 * max(0.0, float(e @ text)) for e in emb if e is not None]
        tc = [float(a @ b) for a, b in zip(emb, emb[1:]) if a is not None and b is not None]
        return {"clip_score": float(np.mean(clip)) if clip else float("nan"),
                "tc_score": float(np.mean(tc)) if tc else float("nan")}
