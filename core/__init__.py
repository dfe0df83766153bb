"""What the API (``app``) and the workers (``worker``) share: the settings (``config``), the
job storage (``storage``), the parameter form (``form``) and API keys (``keys``)."""
