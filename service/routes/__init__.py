"""The HTTP endpoints, one `APIRouter` per concern: queries, gallery images, operations and the page."""
