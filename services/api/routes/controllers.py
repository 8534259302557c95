"""Controller admin routes (robot gateway). Real routes land in a later commit."""

from fastapi import APIRouter

router = APIRouter()
