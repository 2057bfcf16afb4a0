from services.router import main

main()
