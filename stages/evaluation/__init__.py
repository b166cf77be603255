"""Figures and numbers of the evaluate stage, from the upstream stages' artifacts (a library, not a
stage): `plots` draws with matplotlib (Agg), `sections` computes one report section per upstream
stage, `Section` / `Figure` describe what the report shows."""
