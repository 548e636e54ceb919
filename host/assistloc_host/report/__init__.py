"""Accuracy figures of a run against ground truth, in the form of the thesis' Tables 8.1 and 8.2."""
