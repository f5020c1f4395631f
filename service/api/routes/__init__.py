"""One router per resource: jobs, uploads, downloads, health."""
