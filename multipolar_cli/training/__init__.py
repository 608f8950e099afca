"""Stage 3, training: hyperparameters, the transfer heads and policies, training jobs, and the
backends that run them (local processes, Ray)."""
