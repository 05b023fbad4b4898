"""The simulation benchmark (paper, Sec. IV-A protocol) over a live local stack.

4 test scenes of 3 objects (none a demo object), each target prompted by name with a
primitive suited to it (docs/benchmark.md), 10 best grasps per target, held > 3/2/1/0 s.
Methods in one run on the same scenes and seeds: sampler, none, enhance, lensdff.

    python benchmarks/sim.py                 # every method, layout 0
    python benchmarks/sim.py --full          # every method, 3 layouts (mean and spread)
    python benchmarks/sim.py --json out.json

Last line: `sampler_held3s=… none_held3s=… enhance_held3s=… lensdff_held3s=…
lensdff_held0s=… grasps=…` (fractions 0-1).
"""

from __future__ import annotations

import sys

from lensdff.app.main_job import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
