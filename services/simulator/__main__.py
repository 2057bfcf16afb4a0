from services.simulator.service import main

main()
