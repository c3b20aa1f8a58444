"""``python -m paiworld._cpp build``: build (or find) the C++ extension, print where it is."""
import sys

from paiworld._cpp.build import main

if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
