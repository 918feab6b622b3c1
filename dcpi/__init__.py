"""DCPI-Depth: self-supervised monocular depth estimation with dense correspondence priors."""

__version__ = "0.1.0"
