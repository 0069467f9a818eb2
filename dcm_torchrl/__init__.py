"""dcm_torchrl: Dynamic Correlation Matrix based Multi-Q learning (DCM-MultiQ) on TorchRL."""

__version__ = "0.1.0"
