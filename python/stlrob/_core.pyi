"""Type stub of stlrob's private extension module (cpp/bindings)."""

from typing import Dict, List, Sequence, Tuple

import numpy as np
import numpy.typing as npt

hardware_threads: int

class NanError(ValueError):
    """args: (message, node index, row index)."""

NodeTuple = Tuple[int, int, int, int, float, int, int, int]

class Monitor:
    def __init__(self, nodes: Sequence[NodeTuple], n_columns: int, boundary: int, strict_until: bool,
                 rho_max: float, check_nan: bool = True) -> None:
        """check_nan=False: no NaN errors; NaN signal values and NaN arithmetic results are read as 0."""
    def run(self, what: int, rows: npt.NDArray[np.float64], chunked: bool = True) -> npt.NDArray[np.float64]:
        """what: 0 signal, 1 suffix, 2 prefix; rows: (T, n_columns); chunked=False: whole-trace only."""
    def batch(self, what: int, rows: npt.NDArray[np.float64], lengths: List[int],
              threads: int) -> npt.NDArray[np.float64]:
        """what: 0 signal, 1 suffix, 2 prefix (one value per row), -1 robustness (one per episode)."""
    def analysis(self) -> Dict[str, object]: ...

class Online:
    def __init__(self, monitor: Monitor) -> None: ...
    def push(self, sample: npt.NDArray[np.float64]) -> float: ...
    def reset(self) -> None: ...
    @property
    def steps(self) -> int: ...
    @property
    def memory(self) -> int: ...
    @property
    def work(self) -> int: ...
