"""The analysis service: sensitivity studies, remapping tables, comparisons (issue 5)."""
