"""Figures from result objects; every function returns a `matplotlib.figure.Figure`.

Public surface
--------------
plot_decay(result, *, noise_sd, reference_powers, title)
    u(r) per cell on log–log axes with fits, noise band and r^-1, r^-2 guides.
save_figure(fig, path, *, dpi)
    Atomic save; format from the suffix.
"""

from dvcpipe.plots.decay import plot_decay, save_figure

__all__ = ["plot_decay", "save_figure"]
