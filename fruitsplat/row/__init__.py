"""Orchard rows: a walk past a row of trees -> the row's layout (row.json), one fit per tree, a count per tree.

layout.py finds the row frame and the trees' cells from the cameras and sparse points; job.py turns one tree of
a layout into the capture a normal `fruitsplat` run fits; merge.py joins the trees' counts without counting a
fruit twice; evaluate.py scores them per tree and per row; app.py is `fruitsplat-row`.
"""
