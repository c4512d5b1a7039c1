"""The conversion engine: joint GMM, MLPG, MCTE training, conversion and the model file."""
