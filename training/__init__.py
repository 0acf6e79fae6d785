"""Training: shard reader and real-dataset converters, losses, the three-mode step and the
Accelerate trainer. Imports `slamformer` (the model) and reads what `datagen` writes."""
