"""Evaluation: the paper's protocol against ground truth (alignment, geometry, rendering,
trajectory, measurement and annotation accuracy).

Reads a finished run and a ground-truth folder; writes ``RUN/eval/``. See ``docs/evaluation.md``.

Modules: ``config`` (``EvaluateConfig``, ``PARTS``: every setting, with its flag), ``ground_truth``
(``GroundTruth``, ``load_ground_truth``, ``check_ground_truth``), ``align`` (Umeyama, trajectory
Sim(3), trimmed point-to-plane ICP with or without scale, global initialisation), ``run_alignment``
(a run aligned to its GT, its checks, ``eval/alignment.json``), then one module per metric, each with
its core and the stage's part: ``geometry`` (exact cloud → mesh distances, Hausdorff, completeness,
error PLY; ``evaluate_geometry``), ``images`` (masked PSNR / SSIM as scikit-image defines them;
``evaluate_images``), ``trajectory`` (ATE / RPE with evo; ``trajectory_metrics``), ``measurement``
(the pixel-pair protocol; ``MeasureFn``, ``evaluate_measurement``), ``annotation`` (IoU, the
optical-flow propagation baseline; ``AnnotateFn``, ``evaluate_annotation``); ``report``
(``metrics.json``, ``report.md``, ``report.html``), ``stage`` (``main``, ``evaluate_cloud``),
``command`` (``arthrosplat evaluate``) and ``cli`` (``arthrosplat evaluate-trajectory``).
"""
