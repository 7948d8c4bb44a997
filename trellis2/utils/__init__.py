"""Small utilities shared by the training spine: launcher environment, resumable data order. Pure Python /
PyTorch (no Lightning), so any layer may use them."""
