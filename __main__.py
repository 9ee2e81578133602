from ma2cl.core.cli import main

main()
