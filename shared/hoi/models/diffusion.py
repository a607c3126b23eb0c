"""Learned backends on Stable Diffusion's parts (diffusers): the VAE as the encoder E of BTF warping, and the
inpainting UNet as the completer F, started from the temporally fused latent.

Weights are never fetched here: both take a local diffusers model directory (unet/, vae/, text_encoder/,
tokenizer/, scheduler/), named in the config as `encoder: "vae:DIR"` and `completer: "diffusion:DIR"`.
Install with `pip install 'hoi-amodal[diffusion]'`. GPU when there is one (fp16), CPU otherwise (fp32).

The latent grid: the VAE's latent has one cell per 8x8 pixels, anchored at the frame's origin. E hands the pipeline
each frame's latent held constant over its cells' pixels, and with E = the VAE the pipeline snaps the ROI outwards to
the grid (origin and size multiples of 8, `pipeline._frame_masks`), so a region's pixels split into whole latent cells.
Warping samples that image bilinearly and a cell's value is the mean of its 64 pixels: for a translation this is
exactly bilinear warping on the latent grid (the identity when nothing moves), with no resampling of the latent off
its grid. (A latent sampled bilinearly at every pixel and averaged back over the cells blurs it: a white-noise
latent kept a correlation of 0.945 aligned, 0.48 at a 4 px offset.)

Completion of one region (the paper's scheme, fed as diffusers' inpainting pipeline feeds the UNet): the region is
resized to the working size (default 512 px on the long side, aspect ratio kept, padded to multiples of 8; SD was
trained at 512, and a ~150 px region would be ~19 latent cells), the 9-channel UNet gets the occlusion mask M on the
latent grid and the latent of the masked image, the image normalised to [-1, 1] times the keep-mask (the hole at 0,
as SD inpainting was trained); the initial latent is the fused latent times M^_union (the union mask downsampled to
the latent grid and kept soft), noised to the start step s and denoised to the end step e (s = 0 starts from pure
noise, as plain inpainting does); classifier-free guidance 6.0 on the prompt. The result is resized back to the
region, and only pixels inside M change.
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


def _resize(a: np.ndarray, h: int, w: int) -> np.ndarray:
    """To h x w: area averaging when shrinking (a thin hole still shows in the mask), cubic for images and linear for
    masks when growing."""
    if a.shape[:2] == (h, w):
        return a
    grow = h > a.shape[0]
    interp = cv2.INTER_AREA if not grow else cv2.INTER_CUBIC if a.dtype == np.uint8 else cv2.INTER_LINEAR
    return cv2.resize(a, (w, h), interpolation=interp)


class VAEEncoder:
    """E(I) = the Stable Diffusion VAE's latent (mean of the posterior, times the model's scaling factor), handed over
    at image resolution: every pixel carries the latent of its 8x8 cell (see the module's note on the latent grid), so
    warping and attention work on it as on RGB and a cell's mean over whole cells gives the latent back."""

    def __init__(self, path: str | Path):
        from diffusers import AutoencoderKL

        root = _model_dir(path, "vae")
        self.device, self.dtype = _device_dtype()
        self.vae = AutoencoderKL.from_pretrained(root, subfolder="vae").to(self.device, self.dtype).eval()
        self.sf = float(self.vae.config.scaling_factor)
        self.name = f"sd-vae:{root.name}"

    def latent(self, rgb: np.ndarray) -> np.ndarray:
        """[ceil(H/8), ceil(W/8), 4]: the latent cells of an image (sides padded to multiples of 8)."""
        torch = _torch()
        rgb = np.array(pad8(rgb, True))  # a copy: torch.from_numpy warns on a read-only frame, as decoded ones are
        x = torch.from_numpy(rgb).permute(2, 0, 1)[None].to(self.device, self.dtype) / 127.5 - 1
        with torch.no_grad():
            z = self.vae.encode(x).latent_dist.mean * self.sf
        return z[0].permute(1, 2, 0).float().cpu().numpy()

    def encode(self, rgb: np.ndarray) -> np.ndarray:
        h, w = rgb.shape[:2]
        return np.repeat(np.repeat(self.latent(rgb), 8, 0), 8, 1)[:h, :w]

    def decode(self, z: np.ndarray) -> np.ndarray:
        """z sampled at image resolution [H, W, 4] (a region on the latent grid) -> RGB uint8 [H, W, 3]."""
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
    (of `steps` DDIM steps), at `working_size` pixels on the long side (None: at the region's own size). The latent
    the last call started from is kept in `initial_latents` (inspection)."""

    def __init__(self, path: str | Path, encoder=None, steps: int = 50, start: int = 20, end: int | None = None,
                 guidance: float = 6.0, working_size: int | None = 512):
        from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel
        from transformers import CLIPTextModel, CLIPTokenizer

        root = _model_dir(path, "diffusion")
        end = steps if end is None else end
        if not 0 <= start < end <= steps:
            raise ValueError(f"diffusion steps: need 0 <= start < end <= steps, got start={start} end={end} "
                             f"steps={steps}")
        if working_size is not None and (not isinstance(working_size, int) or working_size < 8):
            raise ValueError(f"diffusion working_size: need None or an integer >= 8 (pixels on the long side), "
                             f"got {working_size!r}")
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
        self.steps, self.start, self.end, self.guidance = steps, start, end, guidance
        self.working_size = working_size
        self.encoder = encoder
        self.name = f"diffusion:{root.name}"
        self.initial_latents = None

    def __call__(self, req: CompletionRequest) -> np.ndarray:
        return self.batch([req])[0]

    def working_shape(self, h: int, w: int) -> tuple[int, int]:
        """The size SD sees a region of h x w pixels at, before padding to multiples of 8: `working_size` on the long
        side, the aspect ratio kept."""
        if self.working_size is None:
            return h, w
        s = self.working_size / max(h, w)
        return max(1, round(h * s)), max(1, round(w * s))

    def _prompt(self, prompts: list[str]):
        torch = _torch()
        tok = lambda texts: self.tokenizer(texts, padding="max_length", max_length=self.tokenizer.model_max_length,
                                           truncation=True, return_tensors="pt").input_ids.to(self.device)
        with torch.no_grad():
            cond = self.text_encoder(tok(prompts))[0]
            uncond = self.text_encoder(tok([""] * len(prompts)))[0]
        return torch.cat([uncond, cond])

    def _tensor(self, a: np.ndarray):
        """[H, W, C] -> [C, H, W] on the model's device and dtype."""
        torch = _torch()
        return torch.from_numpy(np.ascontiguousarray(a, np.float32)).permute(2, 0, 1).to(self.device, self.dtype)

    def _latents_of(self, x):
        """The VAE latent of an image [3, H, W] in [-1, 1]."""
        torch = _torch()
        with torch.no_grad():
            return self.vae.encode(x[None]).latent_dist.mean[0] * self.sf

    def _fused_latent(self, req: CompletionRequest, size: tuple[int, int], u8):
        """z_fused * M^_union on the latent grid of the working size, M^_union (u8) the union mask downsampled there.

        req.fused is z_fused * M_union at pixel resolution. Where E is the VAE and the region is at the working size,
        a cell's mean of it is the cell's latent times the share of the cell inside the union: z_fused * M^_union
        itself. Otherwise the fused image (the fused latent, divided back out of M^_union, decoded by this model's
        VAE; or E's RGB) is resized to the working size, encoded and multiplied by u8 (an image resampled, then
        encoded, gives a latent the UNet knows; a resampled latent is not one)."""
        torch = _torch()
        h, w = req.fused.shape[:2]
        if req.fused.shape[2] == 4:  # VAE latents
            cells = _to_latent_grid(pad8(req.fused.astype(np.float32), True))
            if size == (h, w):
                return self._tensor(cells)
            share = _to_latent_grid(pad8(req.union_mask.astype(np.float32), False)[..., None])
            cells = np.divide(cells, share, out=np.zeros_like(cells), where=share > 0)
            with torch.no_grad():  # decoded by this model's VAE, the one that encodes it again
                rgb = _to_uint8(self.vae.decode(self._tensor(cells)[None] / self.sf).sample[0])[:h, :w]
        else:  # E's features (the identity's RGB in 0..1)
            rgb = self.encoder.decode(req.fused) if self.encoder is not None else np.clip(req.fused * 255, 0, 255)
        rgb = pad8(_resize(rgb.astype(np.uint8), *size), True)
        return self._latents_of(self._tensor(rgb) / 127.5 - 1) * u8

    def batch(self, reqs: list[CompletionRequest]) -> list[np.ndarray]:
        """Complete several regions of the same size in one pass (each with its own seed): the same images as one
        by one. Regions of different sizes go one by one."""
        if len({r.frame.shape for r in reqs}) > 1:
            return [self.batch([r])[0] for r in reqs]
        torch = _torch()
        h, w = reqs[0].frame.shape[:2]
        sh, sw = self.working_shape(h, w)
        masks, masked, inits, noises = [], [], [], []
        for r in reqs:
            # the hole at the working size: every pixel it touches (so it covers the region's hole when mapped back)
            hole = pad8((_resize(r.occlusion_mask.astype(np.float32), sh, sw) > 0).astype(np.float32), False)
            union = pad8(_resize(r.union_mask.astype(np.float32), sh, sw), False)
            m8 = self._tensor(_to_latent_grid(hole[..., None]) > 0)
            u8 = self._tensor(_to_latent_grid(union[..., None]))  # M^_union: downsampled, not binarised
            image = self._tensor(pad8(_resize(r.occludee, sh, sw), True)) / 127.5 - 1
            masks.append(m8)
            masked.append(self._latents_of(image * self._tensor(1 - hole[..., None])))  # the hole at 0
            inits.append(self._fused_latent(r, (sh, sw), u8))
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
            dec = _resize(_to_uint8(img)[:sh, :sw], h, w)  # back to the region's size
            rgb[r.occlusion_mask] = dec[r.occlusion_mask]  # only M_occlusion changes
            out.append(rgb)
        return out
