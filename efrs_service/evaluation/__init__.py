"""Evaluation in the paper's terms: accuracy, confusion, feature errors, lead time, Fig. 13."""
