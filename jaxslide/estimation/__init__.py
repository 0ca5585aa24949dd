"""The learned contact estimator (SPEC §8): calibration data, the LSTM and SVR models, training and evaluation."""
