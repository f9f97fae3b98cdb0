# Overlay on config/paper_experiment.yaml (issue 14): DOSMC's linear reaching gain from the
# rule kappa1 = 2 wn instead of the paper's diag(5.1, 4.7). Everything else as the base file.
#
# The rule: wn = sqrt(max eig(B(0)^-1 K)) is the largest natural frequency of the controlled
# model's elastic part at q = 0 (134.9 rad/s here: 108 g, 110 mm, K = 1.2544, d = 1), so
# kappa1 = 269.8 on both coordinates. Why 2 wn: law (15) cancels the drift F (the elastic
# force among it) at the sample and holds its command for h = 10 ms; with wn h = 1.35 the
# elastic force changes within one hold by as much as the reaching demand, and that part of
# the bending mode acts uncancelled. On the error the reaching term kappa1 s is that mode's
# damping (e'' + (kappa1 + alpha) e' + (wn^2 + kappa1 alpha) e with nothing cancelled), and
# kappa1 = 2 wn damps it critically. The paper's simulation gains sit at this scale (5.4 for
# wn 8.2 and 17 rad/s); its experiment reused them on an arm with wn 135 rad/s, which is why
# the shipped file settles in seconds (README, "Why the experiment settles in seconds").
# The rule is refused when wn h >= pi (the loop cannot resolve the mode) or K = 0.
#
# Where it is resolved: core.control.dosmc.resolve_gain_rules(gains, model, dt), called by
# DosmcGains.from_mapping / make_gains(..., model=, dt=). It lives in this subfolder because
# the offline loop (core/simulation/closed_loop.py ControlStack) and controller_node do not
# yet pass the model and the period to make_gains, and every file in config/*.yaml is run by
# warm-up and the kernel test: run it through benchmarks/experiment_study.py --gain-rule or
# test/test_core_dosmc_gain_rule.py, which merge it over the base file and resolve the rule.
controller_node:
  ros__parameters:
    dosmc:
      kappa1: "auto"
