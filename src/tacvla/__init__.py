"""TacVLA: a pi0.5-style vision-language-action policy with contact-gated tactile tokens."""

__version__ = "0.1.0"
