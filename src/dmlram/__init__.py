"""DML-RAM: multimodal next-action prediction for robot arms, as a DVC pipeline."""

__version__ = "0.1.0"
