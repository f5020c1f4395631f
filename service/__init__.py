"""FastAPI front end: uploads, job status, downloads."""
