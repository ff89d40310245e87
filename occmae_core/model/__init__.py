"""The Occupancy-MAE model: encoder, decoders, losses, and the whole model."""
