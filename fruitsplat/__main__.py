"""`python -m fruitsplat` runs the same Hydra app as the `fruitsplat` command."""

from fruitsplat.app import main

if __name__ == "__main__":
    main()
