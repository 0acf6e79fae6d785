"""Simulator-driven generation of long, perturbed, multi-room RGB-D sequences as WebDataset
shards.

Must never import torch, `training`, or slamformer's model code: data generation runs on
machines without torch. It may import `slamformer.core` (torch-free geometry, config, logging).
"""
__version__ = "0.1.0"
