"""The published results: leaderboards, their tables and figures, the demo, the training-under-
filter experiment and the rocket network's verification report.

* `hjgym.boards.manifest` -- the boards' one manifest format: the shared header and the kinds
  (``evaluate``, ``train-then-evaluate``); `hjgym.boards.index` -- the index of every board.
* `hjgym.boards.leaderboard` -- ``hjgym leaderboard``: the evaluate boards under ``leaderboards/``
  from their manifests; `hjgym.boards.site` -- the boards as a static web site (``--html``).
* `hjgym.boards.tables`, `hjgym.boards.figures` -- summaries of rows as text and markdown tables
  and matplotlib figures (matplotlib loads only when drawing).
* `hjgym.boards.demo` -- ``hjgym demo``.
* `hjgym.boards.training` -- RL agents trained under each filter, then evaluated.
* `hjgym.boards.rocket` -- the shipped rocket network's verification report.
"""
