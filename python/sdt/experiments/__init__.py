"""The paper's experiments: grids of (task, method, seed) cells (``grids``), a resumable
runner (``runner``), reports beside the paper's numbers (``report``, ``paper``), the
alignment sweep (``alignment``) and the demo (``demo``)."""
