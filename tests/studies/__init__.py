"""Tests of mspr_torch.studies and of the parameter-study experiment."""
