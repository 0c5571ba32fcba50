"""The data pipeline: RLDS demonstration datasets, the training loader, and the paper's data regimes.

Modules: ``rlds`` (feature spec, writer, reader), ``build`` (the dataset builder CLI), ``loader`` (windows,
chunks, batches, prefetch), ``stats`` (normalisation), ``tokenizer`` (instruction words), ``regimes``
(few-shot, imbalance, noise), ``noise`` (the corruption functions, NumPy and JAX), ``cache`` (where data
lives).
"""
