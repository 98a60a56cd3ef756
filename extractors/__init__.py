"""Pure computation on MuJoCo models and states: scene loading, state replay, door and
handle discovery, handle features. Nothing here reads or writes datasets."""
