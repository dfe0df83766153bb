"""What the API (``app``) and the workers (``worker``) share: the settings (``config``), the
job storage (``storage``), the parameter form (``form``), API keys (``keys``), the job
contract between the two sides (``contract``) and the webhook queue (``webhooks``). It stands
on the engine's pure parts only, never on ``app`` or the worker's adapters
(``tests/test_layout.py``)."""
