csv:
  _target_: lightning.pytorch.loggers.CSVLogger
  save_dir: ${paths.output_dir}
  name: csv
  version: 0             # <output dir>/csv/version_0/metrics.csv; a resumed run continues this file
                         # (trellis2.train keeps its rows: Lightning's CSVLogger would clear it)
