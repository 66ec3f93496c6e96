"""`python -m tacvla.train` (what `torchrun` launches)."""

from tacvla.train import main

main()
