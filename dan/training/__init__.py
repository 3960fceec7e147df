"""dan.training: the DAN building blocks — fixed algorithms (``algorithms``: pure torch functions),
learned models (``models``: nn.Modules), every architecture of the results table as data
(``archs``), the composing module and its builder (``dan``), the unstructured baselines
(``baseline``), the network interface both share (``network``) and the one policy interface
(``policy``) that training and evaluation drive. See docs/architectures.md."""
