"""The data pipeline: RLDS demonstration datasets, the training loader, and the paper's data regimes.

Modules: ``rlds`` (feature spec, writer, reader), ``build`` (the dataset builder CLI), ``loader`` (the in-memory
store, batches, prefetch), ``windows`` (the steps of a window), ``disk_store`` and ``step_index`` (the on-disk
store over a step-major copy), ``stats`` (normalisation), ``statistics_files`` (the statistics and tokenizer
saved beside a dataset), ``tokenizer`` (instruction words), ``regimes`` (few-shot, imbalance, noise), ``noise``
(the corruption functions, NumPy and JAX), ``cache`` (where data lives).
"""
