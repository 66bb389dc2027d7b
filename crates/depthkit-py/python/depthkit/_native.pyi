"""Type stubs of depthkit's Rust extension module (use the `depthkit` package instead)."""

from typing import Dict, List, Optional, Sequence, Union

import numpy as np
import numpy.typing as npt

__version__: str

class DepthkitError(Exception):
    """A depthkit error that is not a missing file or a bad argument."""

class Model:
    @staticmethod
    def open(
        spec: str,
        device: str = "cpu",
        threads: Optional[int] = None,
        dtype: str = "f32",
        max_image_pixels: Optional[int] = None,
    ) -> "Model": ...
    def predict(
        self,
        images: Sequence[Union[str, bytes, npt.NDArray[np.uint8]]],
        batch_size: int = 1,
    ) -> List[npt.NDArray[np.float32]]: ...
    def preprocess(
        self, image: Union[str, bytes, npt.NDArray[np.uint8]]
    ) -> npt.NDArray[np.float32]: ...
    @property
    def source(self) -> str: ...
    @property
    def kind(self) -> str: ...
    @property
    def max_depth(self) -> Optional[float]: ...
    @property
    def dtype(self) -> str: ...
    @property
    def is_run(self) -> bool: ...

def depth_image(predicted_depth: npt.NDArray[np.float32]) -> npt.NDArray[np.uint8]: ...
def metrics(
    pred: npt.NDArray[np.float32],
    gt: npt.NDArray[np.float32],
    mask: Optional[npt.NDArray[np.bool_]],
    align: str,
    pred_kind: str,
    min_depth: float,
    max_depth: float,
) -> Dict[str, float]: ...
def save_outputs(
    predicted_depth: npt.NDArray[np.float32], base: str, overwrite: bool = False
) -> tuple[str, str]: ...
