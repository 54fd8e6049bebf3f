"""Inference with the exported perception models, without torch: what the slim ``[dock]`` install
(``colibri-dock run``) needs.

``tep_detector`` (:class:`TepDetector`: the U-Net heatmap detector via onnxruntime, coarse-to-fine
and ROI tracking), ``axis_regressor`` (:class:`AxisRegressor`: the ResNet34 axis regressor on a crop
at the TEP), ``decode`` (heatmap -> TEP pixel), ``crops`` (the crop around the TEP, its rotation),
``temporal`` and ``averaging`` (the paper's temporal filters), ``model_files`` (the ``models.json``
export folder: found, read and sha256-checked). Training lives in :mod:`colibri_train`, which
depends on this package, never the other way round (a ``.pt`` checkpoint given to the detector or
the regressor is loaded through :mod:`colibri_train` lazily, only when torch is installed).
"""
