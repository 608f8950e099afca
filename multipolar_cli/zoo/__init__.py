"""Stage 2 of the pipeline, the sources: the zoo store, source references, the Hugging Face Hub,
Stable-Baselines3 import and Python controllers. Importing this package does not import torch."""
