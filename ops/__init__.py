"""Operations around the flows: the ``ace`` command line, the session a command runs in
(servers, locks, signals) and the native scale-out stack. Imports flows; flows never import it."""
