"""`python -m lensdff.perception.training`: the trainer (the flags of `lensdff train-vision`)."""

import sys

from lensdff.perception.training.train import train_vision_main

if __name__ == "__main__":
    sys.exit(train_vision_main())
