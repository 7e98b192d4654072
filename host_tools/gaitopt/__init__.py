"""Optimal gaits per pilot (seed Chapter 5), on the host.

One concept per module:

    quartic      Appendix D angle-defined quartic spline as a linear basis (numpy)
    model        the seed's 5-link model (hil_bench.plant.analytic.FiveLink, Appendix B) in
                 medical coordinates, the toe-pivot variant for double stance, inverse dynamics
                 (minimum-norm Eq. 5.5, pseudo-Jacobian Eq. 5.3/5.4)
    poses        boundary postures of the phases from the Chapter 3 / Appendix C kinematics
    parametric   Sec. 5.1: spline nodes -> inverse dynamics -> cost Eq. 5.1 -> SLSQP
    discretised  Sec. 5.2: Euler transcription Eq. 5.8 with constraint forces, cost Eq. 5.9
    cycle        the whole walking cycle in the firmware's own parameters (firmware/control/gait)
    plots        figures like the seed's Figs. 5.2-5.4, 5.7-5.10
    refine       the bench-in-the-loop refinement of a gait set (`gait optimize --bench-refine`)
    cli          `python -m host_tools gait reproduce|optimize`
    proof        the bench comparison of optimised and default sets (`make gait-optimize`)

docs/optimal_gaits.md describes the method and the comparison with the seed.
"""
