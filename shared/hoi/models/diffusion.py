"""Learned backends on Stable Diffusion's parts (diffusers): the VAE as the encoder E of BTF warping, and the
inpainting UNet as the completer F, started from the temporally fused latent.

Weights are never fetched here: both take a local diffusers model directory (unet/, vae/, text_encoder/,
tokenizer/, scheduler/), named in the config as `encoder: "vae:DIR"` and `completer: "diffusion:DIR"`.
Install with `pip install 'hoi-amodal[diffusion]'`. GPU when there is one (fp16), CPU otherwise (fp32).

Completion of one region (the paper's scheme): the occlusion mask M and the occludee-masked image go to the
9-channel inpainting UNet as usual; the initial latent is the fused latent times the union mask (both brought to the
1/8 latent grid), noised to the start step s and denoised to the end step e (s = 0 starts from pure noise, as plain
inpainting does); classifier-free guidance 6.0 on the prompt. Only pixels inside M change. Sides that are not
multiples of 8 are padded (edge pixels repeated, masks with zeros) and cropped back, so latents stay aligned with
the masks.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..amodal.completion import CompletionRequest
from .hub import check


def _torch():
    import torch

    return torch


def _device_dtype():
    torch = _torch()
    if torch.cuda.is_available():
        return torch.device("cuda"), torch.float16
    return torch.device("cpu"), torch.float32


def _model_dir(path: str | Path, kind: str) -> Path:
    try:
        import diffusers  # noqa: F401
    except ImportError:
        raise ValueError("the diffusion backends need diffusers and transformers: "
                         "pip install 'hoi-amodal[diffusion]'") from None
    return check(kind, path)


def pad8(img: np.ndarray, fill_edges: bool) -> np.ndarray:
    """Pad bottom and right to multiples of 8 (the origin stays put, so latent cell (i, j) covers the same pixels)."""
    h, w = img.shape[:2]
    ph, pw = (-h) % 8, (-w) % 8
    if not (ph or pw):
        return img
    mode = cv2.BORDER_REPLICATE if fill_edges else cv2.BORDER_CONSTANT
    return cv2.copyMakeBorder(img, 0, ph, 0, pw, mode, value=0)


def _to_latent_grid(a: np.ndarray) -> np.ndarray:
    """[H, W, C] at pixel resolution (multiples of 8) -> [H/8, W/8, C], the mean of each 8x8 cell."""
    h, w = a.shape[:2]
    return a.reshape(h // 8, 8, w // 8, 8, -1).mean((1, 3))


class VAEEncoder:
    """E(I) = the Stable Diffusion VAE's latent (mean of the posterior, times the model's scaling factor)."""

    scale = 1.0 / 8.0

    def __init__(self, path: str | Path):
        from diffusers import AutoencoderKL

        root = _model_dir(path, "vae")
        self.device, self.dtype = _device_dtype()
        self.vae = AutoencoderKL.from_pretrained(root, subfolder="vae").to(self.device, self.dtype).eval()
        self.sf = float(self.vae.config.scaling_factor)
        self.name = f"sd-vae:{root.name}"

    def encode(self, rgb: np.ndarray) -> np.ndarray:
        torch = _torch()
        h, w = rgb.shape[:2]
        x = torch.from_numpy(pad8(rgb, True)).permute(2, 0, 1)[None].to(self.device, self.dtype) / 127.5 - 1
        with torch.no_grad():
            z = self.vae.encode(x).latent_dist.mean * self.sf
        return z[0].permute(1, 2, 0).float().cpu().numpy()[: -(-h // 8), : -(-w // 8)]

    def decode(self, z: np.ndarray) -> np.ndarray:
        """z sampled at image resolution [H, W, 4] -> RGB uint8 [H, W, 3]."""
        torch = _torch()
        h, w = z.shape[:2]
        lat = torch.from_numpy(_to_latent_grid(pad8(z.astype(np.float32), True))).permute(2, 0, 1)[None]
        with torch.no_grad():
            x = self.vae.decode(lat.to(self.device, self.dtype) / self.sf).sample
        return _to_uint8(x[0])[:h, :w]


def _to_uint8(x) -> np.ndarray:
    return ((x.float().clamp(-1, 1) + 1) * 127.5).round().byte().permute(1, 2, 0).cpu().numpy()


class DiffusionCompleter:
    """Stable Diffusion inpainting, started from the fused latent at step `start` and denoised to step `end`
    (of `steps` DDIM steps). The latent the last call started from is kept in `initial_latents` (inspection)."""

    def __init__(self, path: str | Path, encoder=None, steps: int = 50, start: int = 20, end: int | None = None,
                 guidance: float = 6.0):
        from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel
        from transformers import CLIPTextModel, CLIPTokenizer

        root = _model_dir(path, "diffusion")
        self.device, self.dtype = _device_dtype()
        self.unet = UNet2DConditionModel.from_pretrained(root, subfolder="unet").to(self.device, self.dtype).eval()
        if self.unet.config.in_channels != 9:
            raise ValueError(f"{root / 'unet'}: an inpainting UNet has 9 input channels, this one "
                             f"{self.unet.config.in_channels}")
        self.vae = AutoencoderKL.from_pretrained(root, subfolder="vae").to(self.device, self.dtype).eval()
        self.text_encoder = CLIPTextModel.from_pretrained(root, subfolder="text_encoder").to(self.device, self.dtype)
        self.tokenizer = CLIPTokenizer.from_pretrained(root, subfolder="tokenizer")
        self.scheduler = DDIMScheduler.from_pretrained(root, subfolder="scheduler")
        self.sf = float(self.vae.config.scaling_factor)
        end = steps if end is None else end
        if not 0 <= start < end <= steps:
            raise ValueError(f"diffusion steps: need 0 <= start < end <= steps, got start={start} end={end} "
                             f"steps={steps}")
        self.steps, self.start, self.end, self.guidance = steps, start, end, guidance
        self.encoder = encoder
        self.name = f"diffusion:{root.name}"
        self.initial_latents = None

    def __call__(self, req: CompletionRequest) -> np.ndarray:
        return self.batch([req])[0]

    def _prompt(self, prompts: list[str]):
        torch = _torch()
        tok = lambda texts: self.tokenizer(texts, padding="max_length", max_length=self.tokenizer.model_max_length,
                                           truncation=True, return_tensors="pt").input_ids.to(self.device)
        with torch.no_grad():
            cond = self.text_encoder(tok(prompts))[0]
            uncond = self.text_encoder(tok([""] * len(prompts)))[0]
        return torch.cat([uncond, cond])

    def _latents_of(self, rgb: np.ndarray):
        torch = _torch()
        x = torch.from_numpy(rgb).permute(2, 0, 1)[None].to(self.device, self.dtype) / 127.5 - 1
        with torch.no_grad():
            return self.vae.encode(x).latent_dist.mean[0] * self.sf

    def _fused_latent(self, req: CompletionRequest, union8):
        """z_fused * M_union on the latent grid: the fused VAE latent when E is this VAE, else the VAE's latent of
        the fused image."""
        torch = _torch()
        if req.fused.ndim == 3 and req.fused.shape[2] == 4:  # sampled VAE latents at pixel resolution
            z = torch.from_numpy(_to_latent_grid(pad8(req.fused.astype(np.float32), True))).permute(2, 0, 1)
            z = z.to(self.device, self.dtype)
        else:
            rgb = self.encoder.decode(req.fused) if self.encoder is not None else np.clip(req.fused * 255, 0, 255)
            z = self._latents_of(pad8(rgb.astype(np.uint8), True))
        return z * union8

    def batch(self, reqs: list[CompletionRequest]) -> list[np.ndarray]:
        """Complete several regions of the same size in one pass (each with its own seed): the same images as one
        by one. Regions of different sizes go one by one."""
        if len({r.frame.shape for r in reqs}) > 1:
            return [self.batch([r])[0] for r in reqs]
        torch = _torch()
        h, w = reqs[0].frame.shape[:2]
        masks, masked, inits, noises = [], [], [], []
        for r in reqs:
            occl = pad8(r.occlusion_mask.astype(np.float32), False)
            union = pad8(r.union_mask.astype(np.float32), False)
            m8 = torch.from_numpy(_to_latent_grid(occl[..., None]) > 0).permute(2, 0, 1).to(self.device, self.dtype)
            u8 = torch.from_numpy(_to_latent_grid(union[..., None]) > 0.5).permute(2, 0, 1).to(self.device, self.dtype)
            keep = pad8(r.occludee, True) * (1 - occl[..., None]).astype(np.uint8)
            masks.append(m8)
            masked.append(self._latents_of(keep))
            inits.append(self._fused_latent(r, u8))
            g = torch.Generator().manual_seed(int(r.seed))
            noises.append(torch.randn(inits[-1].shape, generator=g).to(self.device, self.dtype))
        mask, masked_lat, z0, noise = (torch.stack(v) for v in (masks, masked, inits, noises))
        self.scheduler.set_timesteps(self.steps)
        timesteps = self.scheduler.timesteps
        if self.start == 0:
            latents = noise * self.scheduler.init_noise_sigma
        else:
            latents = self.scheduler.add_noise(z0, noise, timesteps[self.start:self.start + 1])
        self.initial_latents = latents.clone()
        text = self._prompt([r.prompt for r in reqs])
        with torch.no_grad():
            for t in timesteps[self.start:self.end]:
                inp = self.scheduler.scale_model_input(torch.cat([latents] * 2), t)
                inp = torch.cat([inp, torch.cat([mask] * 2), torch.cat([masked_lat] * 2)], dim=1)
                eps_u, eps_c = self.unet(inp, t, encoder_hidden_states=text).sample.chunk(2)
                eps = eps_u + self.guidance * (eps_c - eps_u)
                latents = self.scheduler.step(eps, t, latents).prev_sample
            images = self.vae.decode(latents / self.sf).sample
        out = []
        for r, img in zip(reqs, images):
            rgb = r.occludee.copy()
            dec = _to_uint8(img)[:h, :w]
            rgb[r.occlusion_mask] = dec[r.occlusion_mask]  # only M_occlusion changes
            out.append(rgb)
        return out
