"""Small utilities shared by several layers. Pure Python / PyTorch (no Lightning), so any layer may use them."""
