"""trellis2.app — the web demo (entry-point layer): ``python -m trellis2.app --pipeline DIR``.

* :mod:`trellis2.app.adapter` — the pipeline-facing code (defaults read from the pipeline, generate,
  texture); plain Python, no gradio;
* :mod:`trellis2.app.sessions` — per-session folders, removed when a session or the server ends;
* :mod:`trellis2.app.ui` — the gradio page (needs the ``[app]`` extra);
* :mod:`trellis2.app.__main__` — the command line.
"""
