"""depthkit: monocular depth estimation in Rust, for Python.

Depth Anything V2 with the numbers of the transformers ``depth-estimation`` pipeline
(``pixel_values`` bit-identical, ``predicted_depth`` within ~1e-5 relative), without PyTorch::

    import depthkit
    model = depthkit.DepthAnything.from_pretrained("depth-anything/Depth-Anything-V2-Small-hf")
    out = model.predict("photo.jpg")     # a path, a PIL.Image, an H x W x 3 uint8 array, or bytes
    out.predicted_depth                  # float32 numpy [H, W]: the pipeline's predicted_depth
    out.depth                            # the pipeline's 8-bit depth image (PIL.Image with Pillow)

    pipe = depthkit.pipeline("depth-estimation", model="depth-anything/Depth-Anything-V2-Small-hf")
    pipe("photo.jpg")                    # {"predicted_depth": ..., "depth": ...}, as transformers

The computation runs in Rust with the GIL released, so Python threads (and Ray actors) overlap.
Errors are Python exceptions carrying depthkit's message: ``FileNotFoundError`` for a missing
file, ``ValueError`` for a bad image, shape or dtype, :class:`DepthkitError` for the rest.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Union

import numpy as np

from . import _native
from ._native import DepthkitError

__version__: str = _native.__version__

__all__ = [
    "DepthAnything",
    "DepthOutput",
    "DepthEstimationPipeline",
    "DepthkitError",
    "metrics",
    "pipeline",
    "__version__",
]

#: What ``predict`` accepts as one image.
ImageInput = Union[str, "os.PathLike[str]", bytes, np.ndarray, Any]


def _pil():
    try:
        from PIL import Image, ImageOps
    except ImportError:  # Pillow is optional
        return None
    return Image, ImageOps


def _as_input(image: ImageInput, index: int) -> Union[str, bytes, np.ndarray]:
    """One image as the native module takes it: a path, encoded bytes or an RGB uint8 array."""
    if isinstance(image, (str, os.PathLike)):
        return os.fspath(image)
    if isinstance(image, (bytes, bytearray, memoryview)):
        return bytes(image)
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8:
            raise ValueError(
                f"image {index}: expected a uint8 array (H x W x 3, RGB), got dtype {image.dtype}"
            )
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(
                f"image {index}: expected an H x W x 3 RGB array, got shape {image.shape}"
            )
        return image
    pil = _pil()
    if pil is not None and isinstance(image, pil[0].Image):
        # What transformers' load_image does: EXIF orientation applied, then RGB (alpha dropped,
        # palettes and grey expanded by Pillow itself).
        upright = pil[1].exif_transpose(image)
        return np.asarray(upright.convert("RGB"))
    raise ValueError(
        f"image {index}: expected a path, bytes, a PIL.Image or an H x W x 3 uint8 numpy array, "
        f"got {type(image).__name__}"
    )


@dataclass
class DepthOutput:
    """The depth of one image."""

    #: float32 ``[H, W]`` at the image's own size: relative models give disparity-like values
    #: (larger = nearer), metric models metres. The transformers pipeline's ``predicted_depth``.
    predicted_depth: np.ndarray
    #: ``"relative"`` or ``"metric"``.
    kind: str
    _depth: Any = field(default=None, repr=False, compare=False)

    @property
    def depth(self) -> Any:
        """The pipeline's 8-bit ``depth`` image (min-max normalised): a ``PIL.Image`` when
        Pillow is installed, else a uint8 ``[H, W]`` array."""
        if self._depth is None:
            gray = _native.depth_image(self.predicted_depth)
            pil = _pil()
            self._depth = pil[0].fromarray(gray) if pil is not None else gray
        return self._depth


    def save(self, base: Union[str, "os.PathLike[str]"], overwrite: bool = False) -> List[str]:
        """Writes ``<base>.npy`` (float32 ``predicted_depth``) and ``<base>.png`` (the 8-bit
        depth image) with the same bytes as ``depthkit predict``, each written to a temporary
        name and renamed into place. Existing files raise ``FileExistsError`` unless
        ``overwrite``, which replaces only files that depthkit wrote. Returns the two paths."""
        npy, png = _native.save_outputs(self.predicted_depth, os.fspath(base), overwrite)
        return [str(npy), str(png)]


class DepthAnything:
    """A depth model: Depth Anything V2 (relative or metric), or a ``depthkit train`` run."""

    def __init__(self, native: "_native.Model") -> None:
        self._native = native

    @classmethod
    def from_pretrained(
        cls,
        model: Union[str, "os.PathLike[str]"] = "depth-anything/Depth-Anything-V2-Small-hf",
        *,
        device: str = "cpu",
        threads: Optional[int] = None,
        dtype: str = "f32",
        max_image_pixels: Optional[int] = None,
    ) -> "DepthAnything":
        """Loads a model.

        Args:
            model: a Hugging Face hub id (``org/name``, optionally ``@revision``; downloaded
                once into the standard cache, ``HF_HUB_OFFLINE``/``HF_HOME``/``HF_ENDPOINT``
                honoured), a local folder with ``config.json`` and ``model.safetensors``, an
                original ``depth_anything_v2_vits.pth`` checkpoint, or a ``depthkit train``
                run folder (its best checkpoint).
            device: ``"cpu"``, ``"auto"``, ``"cuda"``, ``"cuda:N"`` or ``"metal"`` (the GPU
                ones need a build with that feature).
            threads: CPU threads for this model (default: all cores, shared with the process).
            dtype: ``"f32"`` (the reference's numbers) or ``"bf16"`` (bf16 inputs to the
                matrix products on AMX / AVX512-BF16 CPUs; f32 elsewhere, see :attr:`dtype`).
            max_image_pixels: refuse larger images (decompression-bomb guard; default
                Pillow's limit, 178 956 970).
        """
        native = _native.Model.open(
            os.fspath(model),
            device=device,
            threads=threads,
            dtype=dtype,
            max_image_pixels=max_image_pixels,
        )
        return cls(native)

    def predict(self, image: ImageInput) -> DepthOutput:
        """The depth of one image: a path, a ``PIL.Image``, an ``H x W x 3`` uint8 RGB array
        (any strides) or the bytes of an encoded file."""
        (depth,) = self._native.predict([_as_input(image, 0)])
        return DepthOutput(depth, self.kind)

    def predict_batch(
        self, images: Sequence[ImageInput], batch_size: int = 4
    ) -> List[DepthOutput]:
        """The depth of each image, ``batch_size`` at a time (images of one preprocessed size
        share a forward pass; the results equal :meth:`predict` one by one). Ctrl-C stops it
        between batches."""
        inputs = [_as_input(x, i) for i, x in enumerate(images)]
        return [DepthOutput(d, self.kind) for d in self._native.predict(inputs, batch_size)]

    def preprocess(self, image: ImageInput) -> np.ndarray:
        """The processor's ``pixel_values``, float32 ``[1, 3, H, W]``, bit-identical to
        transformers' ``DPTImageProcessor`` (Depth Anything models only)."""
        return self._native.preprocess(_as_input(image, 0))

    @property
    def kind(self) -> str:
        """``"relative"`` or ``"metric"``."""
        return self._native.kind

    @property
    def max_depth(self) -> Optional[float]:
        """A metric model's ``max_depth`` in metres (its output ceiling); else ``None``."""
        return self._native.max_depth

    @property
    def dtype(self) -> str:
        """The arithmetic in force: ``"f32"`` or ``"bf16"``."""
        return self._native.dtype

    @property
    def source(self) -> str:
        """Where the model came from."""
        return self._native.source

    def __repr__(self) -> str:
        return f"DepthAnything({self.source!r}, kind={self.kind!r})"


class DepthEstimationPipeline:
    """The transformers ``depth-estimation`` pipeline's call shape, on depthkit."""

    task = "depth-estimation"

    def __init__(self, model: DepthAnything, batch_size: int = 1) -> None:
        self.model = model
        self.batch_size = batch_size

    def __call__(
        self, inputs: Union[ImageInput, Sequence[ImageInput]], **kwargs: Any
    ) -> Union[Dict[str, Any], List[Dict[str, Any]]]:
        """One image gives ``{"predicted_depth": float32 [H, W] numpy array, "depth": PIL
        image}``; a list gives a list of those. (transformers returns ``predicted_depth`` as
        a torch tensor; here it is the same values as numpy.)"""
        if kwargs:
            raise ValueError(f"unsupported pipeline arguments: {', '.join(sorted(kwargs))}")
        single = not isinstance(inputs, (list, tuple))
        images = [inputs] if single else list(inputs)
        outs = self.model.predict_batch(images, batch_size=self.batch_size)
        results = [{"predicted_depth": o.predicted_depth, "depth": o.depth} for o in outs]
        return results[0] if single else results


def pipeline(
    task: str = "depth-estimation",
    model: Union[str, "os.PathLike[str]", DepthAnything] = "depth-anything/Depth-Anything-V2-Small-hf",
    *,
    device: str = "cpu",
    threads: Optional[int] = None,
    dtype: str = "f32",
    batch_size: int = 1,
) -> DepthEstimationPipeline:
    """``transformers.pipeline("depth-estimation", model=...)``, on depthkit."""
    if task != "depth-estimation":
        raise ValueError(f"task {task!r}: depthkit has the 'depth-estimation' pipeline only")
    if not isinstance(model, DepthAnything):
        model = DepthAnything.from_pretrained(model, device=device, threads=threads, dtype=dtype)
    return DepthEstimationPipeline(model, batch_size=batch_size)


def metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    mask: Optional[np.ndarray] = None,
    align: str = "lsq-disparity",
    *,
    pred_kind: Optional[str] = None,
    min_depth: float = 1e-3,
    max_depth: Optional[float] = None,
) -> Dict[str, float]:
    """The standard depth metrics of one ``[H, W]`` prediction against metric ground truth.

    Args:
        pred: the prediction (disparity-like for relative models, metres for metric ones).
        gt: ground-truth depth in metres; non-finite values are ignored.
        mask: optional boolean ``[H, W]``, True where ``gt`` is valid.
        align: ``"none"``, ``"median"``, ``"lsq-depth"`` or ``"lsq-disparity"`` (the MiDaS /
            Depth Anything protocol: least-squares scale and shift in disparity).
        pred_kind: ``"disparity"`` or ``"depth"``; default ``"disparity"`` for
            ``lsq-disparity`` and ``"depth"`` otherwise.
        min_depth, max_depth: the evaluated range of ``gt`` (``max_depth`` default: no limit).

    Returns:
        ``abs_rel, sq_rel, rmse, rmse_log, log10, silog, d1, d2, d3`` (as ``depthkit eval``
        computes them) and the fit's ``scale`` and ``shift``.
    """
    if pred_kind is None:
        pred_kind = "disparity" if align == "lsq-disparity" else "depth"
    p = np.asarray(pred, dtype=np.float32)
    g = np.asarray(gt, dtype=np.float32)
    if p.ndim != 2 or g.ndim != 2:
        raise ValueError(f"metrics: expected 2-D arrays, got pred {p.shape} and gt {g.shape}")
    m = None if mask is None else np.asarray(mask, dtype=bool)
    top = float(np.finfo(np.float32).max) if max_depth is None else float(max_depth)
    return _native.metrics(p, g, m, align, pred_kind, float(min_depth), top)
