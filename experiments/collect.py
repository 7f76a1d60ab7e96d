"""Collect a multirun directory into a table, plot and comparison recording (same as `fruitsplat-collect`)."""

from fruitsplat.collect import main

if __name__ == "__main__":
    main()
