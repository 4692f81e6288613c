"""``hinted-experiment``, split by job: ``config`` (the YAML schema and which configs may
share a table), ``run`` (generators, training, evaluation), ``results`` (predictions,
runs.json, overviews, merging), ``tables`` and ``plots``; ``cli`` is the command."""
