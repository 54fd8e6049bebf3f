"""The TEP heatmap detector's training task: ``model`` (U-Net ResNet34), ``task`` (``TepTask``,
``TepConfig``), ``losses``, ``metrics``, ``evaluate`` and ``cli`` (``colibri-train tep`` /
``eval tep``)."""
