"""PyTorch reference implementation of ScaleHP (detector, hand decoder, solver, training)."""
