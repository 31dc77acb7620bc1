"""``python -m experiments STUDY [options]``: see :mod:`experiments.command`."""

from experiments.command import main

if __name__ == "__main__":
    main()
