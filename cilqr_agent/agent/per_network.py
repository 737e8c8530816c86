"""One object per road network, for what is computed once from a network and kept for its life."""

from __future__ import annotations

import weakref


class PerNetwork:
    """A base for classes built from a road network: :meth:`of` returns the one instance of a network object.

    The instances are held by their network weakly, so that each goes with its network: highway-env builds a new
    network at every reset, so a reset (or another env) gets a new instance and nothing is read from a road that no
    longer exists. A network changed in place (lanes added by hand between steps) is not noticed."""

    _by_network: "weakref.WeakKeyDictionary"

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        cls._by_network = weakref.WeakKeyDictionary()  # each subclass its own

    @classmethod
    def of(cls, network):
        try:
            return cls._by_network[network]
        except KeyError:
            instance = cls._by_network[network] = cls(network)
            return instance
        except TypeError:  # not weak-referenceable: no cache
            return cls(network)
