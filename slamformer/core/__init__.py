"""Torch-free core shared by every package: numpy geometry, the config system, logging and
atomic file writes.

This subpackage must never import torch (directly or through slamformer's model modules):
`datagen` imports it and has to run where torch is absent. A test enforces this.
"""
