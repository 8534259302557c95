"""The operator dashboard: server-rendered pages (Jinja2) on the job service's database.

``routes.router`` is included by ``services.api.app.create_app``. It reads only the database
(never the broker) and changes jobs only through the operator actions of
``services.jobs.actions`` (the same table the REST API uses).
"""
