"""Routers, one per resource; create_app includes them."""
