"""Pieces shared by the algorithm, the attacks and the evaluation."""
