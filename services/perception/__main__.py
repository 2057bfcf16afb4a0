from services.perception.service import main

main()
