"""Stage 4, results: the paper's metric, confidence intervals, tables and figures."""
