"""Offline experiments of the study's methods (parameter sweeps such as the Fig. 6 diffusion-time study)."""
