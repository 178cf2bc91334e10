"""`graphmpc report`: the paper's figures reproduced as PNGs from closed-loop runs, plus report.md.

One module per figure (fig5_static, fig6_moving, fig8_multi, fig10_figure_eight, timing, models,
fleet), each with `NAME`, `TITLE`, `jobs(cfg) -> [Job]` (the closed loops it needs: a Job, or
fleet's FleetJob, each with `execute(progress)`) and `draw(results, cfg) -> (figure, reading)`;
`style` is the shared look, `runs` runs the jobs and `build` puts it together. Every number in
a reading line is computed from the runs drawn.
"""

FIGURES = (
    "fig5_static",
    "fig6_moving",
    "fig8_multi",
    "fig10_figure_eight",
    "timing",
    "models",
    "fleet",
)
