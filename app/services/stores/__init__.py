"""Where the participant hot paths read and write: one store per database, chosen once at start-up.

``base`` holds the interfaces (:class:`~app.services.stores.base.SessionStore`,
:class:`~app.services.stores.base.LabelStore`) and :func:`~app.services.stores.base.stores_for`,
which the app factory calls once; ``sqlite`` and ``postgres`` hold the two implementations. The
business rules they share (identity, resume, completion, the bodies) are the pure functions of
:mod:`app.services.participants` and :mod:`app.services.teach`; a store only reads and writes.
"""
