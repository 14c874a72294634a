"""Evaluation: the paper's protocol against ground truth (alignment, geometry, rendering,
trajectory, measurement and annotation accuracy).

Reads a finished run and a ground-truth folder; writes ``RUN/eval/``. See ``docs/evaluation.md``.

Modules: ``align`` (Umeyama, trajectory Sim(3), trimmed point-to-plane ICP with or without scale,
global initialisation), ``geometry`` (exact cloud → mesh distances, Hausdorff, completeness, error
PLY), ``images`` (masked PSNR / SSIM as scikit-image defines them), ``measurement`` (the pixel-pair
protocol; ``MeasureFn``), ``annotation`` (IoU, the optical-flow propagation baseline;
``AnnotateFn``), ``report`` (``metrics.json``, ``report.md``, ``report.html``), ``pipeline``
(``EvaluateConfig``, ``main``, ``evaluate_cloud``), ``command`` (``arthrosplat evaluate``),
``trajectory`` and ``cli`` (ATE / RPE with evo, ``arthrosplat evaluate-trajectory``).
"""
