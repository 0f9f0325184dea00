"""The render child process: ``python -m grindstack.render job.json`` runs
:func:`grindstack.render.turntable._child_main` (:func:`render_turntable` starts it)."""

import sys

from grindstack.render.turntable import _child_main

if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1]))
