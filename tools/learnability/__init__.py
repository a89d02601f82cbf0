"""The learnability probe: the real forecaster and fine-tuning loss on a synthetic family whose
winning world the scene shows (``python -m tools.learnability``). Not part of the package."""
