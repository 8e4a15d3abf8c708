"""Integrations with other libraries. Each submodule imports its library itself, so
``import torch_incsfa`` never needs them (``torch_incsfa.contrib.torchrl`` needs torchrl
and tensordict)."""
