"""Learners on the batched simulator: one readable file per algorithm family."""
