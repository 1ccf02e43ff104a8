"""DRIFT rank modulation for PyTorch Conv1d U-Nets, rank schedulers and DRIFT-DAgger."""

__version__ = "0.1.0"
