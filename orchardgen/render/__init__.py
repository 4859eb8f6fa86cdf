"""The Blender stage. Everything under this package imports bpy and runs only inside a render worker
process (``python -m orchardgen.render.worker JOB.json``), never in the CLI process."""
