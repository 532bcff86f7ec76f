"""Person detectors that need no trained weights: an image in, person boxes out.

* :mod:`~sdca_models.app.detectors.hog` — OpenCV's HOG + linear SVM people detector (Dalal & Triggs,
  CVPR 2005), the ``[detect]`` extra (``pip install 'sdca[detect]'``).

Every detector returns ``(N, 5)`` float32 rows ``x1, y1, x2, y2, score`` in pixels of the image it was
given; the box → feet → BEV adapter they feed is a baseline of the evaluation room
(:func:`sdca_models.evaluation.baselines.boxes_to_bev_density`). Method and measured recall:
``docs/application.md``.
"""

from sdca_models.app.detectors.hog import detect_people, nms

__all__ = ["detect_people", "nms"]
