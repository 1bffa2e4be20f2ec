"""The scripts that train and export the aesthetics model and its read-outs, with the model card. They import the
pipeline; the files they produce are the pipeline's package data (``server/pipeline/aesthetics/models/``, found through
``server.pipeline.aesthetics.resources``)."""
