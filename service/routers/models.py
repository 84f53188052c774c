"""GET /models: the loaded checkpoints' cards, with a training summary instead of the history."""
from __future__ import annotations

from fastapi import APIRouter

from ..schemas import ErrorResponse, ModelsResponse, model_card_out
from .deps import State

router = APIRouter(tags=["models"])


@router.get("/models", response_model=ModelsResponse, summary="Loaded checkpoints",
            responses={503: {"model": ErrorResponse, "description": "models still loading"}})
async def list_models(state: State) -> ModelsResponse:
    registry = state.require_registry()
    return ModelsResponse(models=[model_card_out(card) for card in registry.cards()])
