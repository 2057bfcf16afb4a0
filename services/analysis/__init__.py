"""The analysis service: sensitivity studies, remapping tables, comparisons."""
