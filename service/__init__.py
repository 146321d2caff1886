"""The HTTP re-localization service: FastAPI over onnxruntime, reading a model bundle (no torch).

``service.app.create_app(settings)`` builds the app; ``larpose serve`` runs it under uvicorn.
Imports only the torch-free ``larpose`` core, never torch, models, training or export.
"""
