"""Reports of a finished experiment: ``tables`` (markdown, LaTeX, ranking, plots), ``page`` (the static
HTML page with images, error maps and crops), ``curve`` (error against budget over several sweeps).
They read the store and never run a method, except ``curve``, which runs its budgets' sweeps first.
"""
