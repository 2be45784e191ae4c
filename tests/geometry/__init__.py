"""Tests of dlsr_torch.geometry."""
