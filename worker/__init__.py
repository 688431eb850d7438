"""The detection worker (Celery): runs jobs from the queue with ``mslcore``; its client, settings and storage."""
