"""Training-side torch code: the VAE, memory LSTM and actor-critic networks, the five training stages, evaluation."""
