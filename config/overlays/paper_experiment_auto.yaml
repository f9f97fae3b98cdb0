# Overlay on config/paper_experiment.yaml (issue 14): DOSMC's linear reaching gain from the
# rule kappa1_i = 2 wn_i instead of the paper's diag(5.1, 4.7). Everything else as the base file.
#
# The rule: wn_i = sqrt((B(0)^-1 K)_ii) is the natural frequency of coordinate i's own elastic
# term in the controlled model at q = 0 (134.9 rad/s on both coordinates here: 108 g, 110 mm,
# K = 1.2544, d = 1, the same as the largest modal frequency), so kappa1 = [269.8, 269.8].
# Why: law (15) cancels the drift F (the elastic force among it) at the sample and holds its
# command for h = 10 ms; within the hold the elastic acceleration B^-1 K (q - q_k) is not
# cancelled, and with wn h = 1.35 it is as large as the reaching demand (on average an extra
# damping (h/2) B^-1 K against the motion, far above the file's kappa1: the arm crawls). On
# coordinate i the reaching term kappa1 s is the damping of its elastic term, and
# kappa1_i = 2 wn_i damps e'' + (kappa1 + alpha) e' + (wn_i^2 + kappa1 alpha) e critically even
# with none of that term cancelled. The paper's simulation gain sits at this scale (5.4 for
# wn_i 8.2 rad/s); its experiment reused it on an arm with wn_i 135 rad/s, which is why the base
# file settles in seconds (README, "Why the experiment settles in seconds"). Refused when
# wn h >= pi (wn = sqrt(max eig(B^-1 K)): the loop cannot resolve a mode) or without stiffness.
#
# Where it is resolved: core.control.dosmc.resolve_gain_rules(gains, model, dt), called by
# make_gains(..., model=, dt=): once at start-up by controller_node (which then shows, and
# changes live from, the resolved numbers; it logs "dosmc.kappa1: 'auto' resolved to [...]")
# and by the offline loop (ControlStack). Use it after the base file:
#   controller_node --ros-args --params-file config/paper_experiment.yaml \
#       --params-file config/overlays/paper_experiment_auto.yaml
# It is a subfolder because it is an overlay, not a scenario: warm-up and the kernel test run
# every config/*.yaml as a whole scenario.
controller_node:
  ros__parameters:
    dosmc:
      kappa1: "auto"
