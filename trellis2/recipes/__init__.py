"""trellis2.recipes: end-to-end recipes over the training entry and the pipelines, on top of both.

- :mod:`~trellis2.recipes.train_tiny`: the tiny image-to-3D generator trained end to end on a CPU
  (``tools/train_tiny_generator.py``);
- the ``toy`` experiment's plugins (the training spine's test fixture): the model ``toy_mlp``
  (:mod:`~trellis2.recipes.toy_mlp`), the system ``toy_regression`` (:mod:`~trellis2.recipes.toy_regression`),
  the data module ``synthetic_vectors`` (:mod:`~trellis2.recipes.synthetic_vectors`) and its resumable data
  order (:mod:`~trellis2.recipes.resumable`). The registries import them on first lookup.

Nothing is imported here: a registry lookup of ``toy_mlp`` loads torch only, not this package's other modules.
"""
