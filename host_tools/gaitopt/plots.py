"""Figures like the seed's Figs. 5.2-5.4 (parametric) and 5.7-5.10 (discretised), to PNG."""
import numpy as np

LABELS = ("torso", "stance hip", "stance knee", "swing hip", "swing knee")


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def angles(path, t, q, title):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for j in range(5):
        ax.plot(t, np.degrees(q[j] if q.shape[0] == 5 else q[:, j]), label=LABELS[j])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("angle (deg, medical)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def torques(path, t, tau, names, title, t_steps=False):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for j, n in enumerate(names):
        if t_steps:
            ax.step(t, tau[:, j], where="post", label=n)
        else:
            ax.plot(t, tau[:, j], label=n)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("torque (N m)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
