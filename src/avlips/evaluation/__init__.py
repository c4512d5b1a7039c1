"""Parts of the evaluation (Section V of the paper): folds, metrics, baselines, robustness conditions, protocol,
reports. :mod:`avlips.evaluation.run` puts them together behind ``avlips evaluate``."""
